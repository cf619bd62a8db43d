"""training: Bi-GRU mixture density force models (Lightning) and incremental mixtures."""
