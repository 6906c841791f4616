# One-hot pool ID + own observation -> MLP (4 x 64).
name: id_mlp
