"""Shared building blocks of forcewatch that import nothing of ours."""
