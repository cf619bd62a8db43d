"""Tests of training/ (the Bi-GRU mixture density models, configs, mixtures)."""
