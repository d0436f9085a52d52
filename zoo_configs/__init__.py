"""rl-zoo style hyperparameter files, installed as package data so that `-conf` has a default in any install."""
