"""The base every forcewatch package builds on: errors, files, manifests. Imports nothing of
ours."""
