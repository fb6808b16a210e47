"""Learning machinery that knows no system: the ranker interface every predictor declares and
the one registry of predictor kinds (:mod:`.protocols`), predictor checkpoints
(:mod:`.checkpoint`), the torch training loop (:mod:`.train_loop`) and the numpy inference
engine (:mod:`.numpy_engine`)."""
