"""The stereo-dic command line."""
