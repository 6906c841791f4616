# Capability skips the graph and joins the head (aware, not communicated).
name: ca_gnn
