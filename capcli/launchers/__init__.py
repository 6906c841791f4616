"""Cluster launchers: checks that Slurm or Ray is there before a sweep is sent to it
(``capcli.launchers.checks``), and capcli's Ray launcher plugin for Hydra
(``capcli.launchers.ray``, found by Hydra through ``hydra_plugins/capcli_ray_launcher``)."""
