"""The specs the entry points name. Torch-free, like capcli's own: ``capcli report`` and ``capcli runs``
read specs without loading torch, so the actor and the env are dotted paths, imported when a run needs them."""

from __future__ import annotations

from dataclasses import dataclass, replace

from capcli.registry import HMT, HSN
from capcli.schema import ArchConfig
from capcli.specs import ArchSpec, EnvSpec, Inputs, Scene


@dataclass
class AttnConfig(ArchConfig):
    """``arch=ca_attn``: capcli's arch settings (name, hidden, aggregation) and the attention's own."""

    heads: int = 2
    """Attention heads; ``hidden`` must be a multiple of it."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.heads < 1 or self.hidden % self.heads:
            raise ValueError(f"arch.heads must be >= 1 and divide arch.hidden={self.hidden}, got {self.heads}")


CA_ATTN = ArchSpec(
    name="ca_attn",
    label="CA+CC(Attn)",
    colour="#CC79A7",
    inputs=Inputs.CAPABILITY_COMM,
    graph=True,
    builder="capcli_plugin_example.attn:build",
    description="CA+CC with attention weights over teammates' messages instead of a sum",
    config=AttnConfig,
)

HSN_SPEED = EnvSpec(
    name="hsn_speed",
    title="HSN-speed",
    capabilities=("sensing radius", "speed"),
    episode_steps=HSN.episode_steps,
    env_class="capcli_plugin_example.speed:HSNSpeedEnv",
    pool="capcli_plugin_example.speed:pool",
    new_robots="capcli_plugin_example.speed:new_robots",
    new_robots_text="radius ~ U(0.2, 0.6), speed ~ U(0.5, 1) (x 0.15 m/s)",
    variants=("paper",),
    paper_total_steps=None,  # the paper never ran it: reports show no budget share
    metrics=HSN.metrics,
    table_columns=HSN.table_columns,
    by_step=HSN.by_step,
    box_metrics=HSN.box_metrics,
    summary=HSN.summary,
    geometry=HSN.geometry,
    scene=Scene(disc_capability=0, label_names=("r", "v")),
)

HMT_BATTERY = replace(
    HMT,
    name="hmt_battery",
    title="HMT-battery",
    capabilities=(*HMT.capabilities, "battery"),  # the env reads each by name: this is the one list of them
    env_class="capcli_plugin_example.battery:BatteryHMTEnv",
    pool="capcli_plugin_example.battery:pool",
    new_robots="capcli_plugin_example.battery:new_robots",
    new_robots_text="lumber ~ U(0, 1), concrete = 1 - lumber, battery in [0.35, 1)",
    paper_total_steps=None,
    # A robot is coloured by what it carries (the first two shown columns, HMT's); the charge beside them is
    # shown by its id in Foxglove's scene (capcli.store.episodes.scene.extra_state).
    scene=Scene(load_colours=True, label_names=("L", "C", "B")),
)
