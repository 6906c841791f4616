# capcli's defaults (capcli.schema.AlgoConfig): GAE(0.95), 4 epochs, clip 0.2, entropy 0.01.
name: mappo
