"""Training and evaluation of the policies."""
