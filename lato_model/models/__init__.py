"""Models composed from ``lato_model.sparse``: the T-Voxel VAE (``vae``) and the flows."""
