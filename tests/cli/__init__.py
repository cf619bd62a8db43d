"""Tests of forcewatch/: the command line, the incremental loop and summary, packaging."""
