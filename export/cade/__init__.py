"""CADE training: network, advantages, FOCOPS losses, safety layer and the training loop."""
