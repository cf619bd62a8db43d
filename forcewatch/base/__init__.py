"""The base every forcewatch package builds on: errors, files, manifests, config sections.

Imports nothing of ours (tests/test_import_layers.py).
"""
