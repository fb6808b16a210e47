"""Learning machinery that knows no system: the ranker interface every predictor declares and
the one registry of predictor kinds (:mod:`.protocols`), predictor checkpoints
(:mod:`.checkpoint`), the one torch training loop and its two recipes (:mod:`.train_loop`) and
the numpy inference engine of every trained net (:mod:`.numpy_engine`)."""
