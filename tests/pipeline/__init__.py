"""Tests of pipeline/ (readers, ingest, recipes, window datasets, executors)."""
