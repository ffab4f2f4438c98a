"""Readers and writers of scene formats (one module per format) and image files."""
