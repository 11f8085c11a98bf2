"""Small general-purpose helpers used across the package (files, safe unpickling)."""
