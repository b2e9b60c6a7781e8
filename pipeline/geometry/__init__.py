"""Pure computation on mesh arrays: cleaning, VDF sampling, labels, reconstruction (numpy/numba/scipy)."""
