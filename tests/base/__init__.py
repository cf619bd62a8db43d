"""Tests of forcewatch/base/ (files, manifests, errors)."""
