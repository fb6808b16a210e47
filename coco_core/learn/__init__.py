"""Learning machinery that knows no system: predictor checkpoints and their kind registry
(:mod:`.checkpoint`), the torch training loop (:mod:`.train_loop`), the numpy inference
engine (:mod:`.numpy_engine`) and the two ranking protocols an online solver dispatches on
(:mod:`.protocols`)."""
