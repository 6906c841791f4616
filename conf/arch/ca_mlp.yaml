# Capability + own observation -> MLP (4 x 64).
name: ca_mlp
