# Capability in the encoder input, so it is communicated through the graph.
name: ca_cc_gnn
