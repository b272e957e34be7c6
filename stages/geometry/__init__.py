"""Point clouds and the pruning geometry of each branch."""
