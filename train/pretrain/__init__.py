"""Self-supervised pretraining (DINO, iBOT) and the probes that judge a backbone."""
