"""Generative models of 5x5 voxel bodies for the EDA loop: MEC-VAE (and its ablations) and the UMDA baseline."""
