"""Hydra's entry to capcli's Ray launcher: registers ``hydra/launcher=capcli_ray``.

Hydra imports every module under the ``hydra_plugins`` namespace package at start-up, keeps
the ``Launcher`` subclasses it finds, and instantiates launchers only from this package; the
work is done in ``capcli.launchers.ray`` (which imports ``ray`` only when a sweep is launched).
"""

from hydra.core.config_store import ConfigStore

from capcli.launchers.ray import CapcliRayLauncherConf, RayTaskLauncher


class CapcliRayLauncher(RayTaskLauncher):
    """Each job of the sweep as one Ray task on an existing (or a private local) Ray cluster."""


ConfigStore.instance().store(group="hydra/launcher", name="capcli_ray", node=CapcliRayLauncherConf,
                             provider="capcli")
