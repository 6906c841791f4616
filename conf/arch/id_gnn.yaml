# One-hot pool ID in the GNN encoder.
name: id_gnn
