"""Random-fold collection and the on-disk dataset it writes."""
