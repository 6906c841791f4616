"""``foxglove.SceneUpdate`` frames for the ``/scene`` topic, and the world geometry they draw.

The world (arena bounds, zones, seconds per decision step) travels in the file's metadata so
that Foxglove and ``capcli replay`` draw an episode from the file alone. Entities carry the
frame's log time as their timestamp, which is how Foxglove places them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from capcli.specs import GENERIC_WORLD, Scene

ZONE_COLOURS = {
    "lumber depot": (0.55, 0.35, 0.15),
    "concrete depot": (0.55, 0.55, 0.6),
    "construction site": (0.2, 0.6, 0.25),
}
LOAD_COLOURS = ((0.55, 0.35, 0.15), (0.55, 0.55, 0.6))
"""HMT robots carrying lumber / concrete take their depot's colour; empty robots are blue."""
ROBOT_COLOUR = (0.12, 0.45, 0.85)
ROBOT_RADIUS = 0.05


def scene_of(env: str) -> Scene:
    """How ``env``'s robots are drawn (its spec's ``scene``); the generic drawing (positions and ids) for an env
    the registry does not know, never another env's."""
    from capcli import registry

    spec = registry.find_env(env)
    return spec.scene if spec is not None else Scene()


def world_for(env: str, world: dict[str, Any] | None) -> dict[str, Any]:
    """The file's own ``world``, or (older files) the env's geometry from ``capcli.envs.world``; the generic
    square for an env the registry does not know."""
    if world:
        return world
    from capcli import registry

    if registry.find_env(env) is None:
        return dict(GENERIC_WORLD)
    from capcli.envs.world import world_geometry

    return world_geometry(env)


def robot_colour(env: str, load: Sequence[float]) -> tuple[float, float, float]:
    """What a robot carries (the first two shown values: HMT's lumber and concrete) as its colour; a subclass's
    further shown state (a battery's charge) does not colour it."""
    carried = list(load[:2])
    if scene_of(env).load_colours and len(carried) == 2 and max(carried) > 0:
        return LOAD_COLOURS[int(carried[1] > carried[0])]
    return ROBOT_COLOUR


def extra_state(env: str, load: Sequence[float]) -> list[float]:
    """The shown per-robot state beyond what the robot's colour says (HMT's carried materials): an env's own
    declared state (a battery's charge), which the robot's label shows."""
    return [float(v) for v in load[2 if scene_of(env).load_colours else 0:]]


class SceneFrames:
    """``foxglove.SceneUpdate`` frames of one episode: a world entity and a robots entity.

    The message is built once per episode and only positions, colours, timestamps and the
    step label change per frame (building protobuf objects in Python is what costs).
    """

    def __init__(
        self, env: str, world: dict[str, Any] | None, capabilities: Sequence[Sequence[float]], episode_index: int
    ):
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        world = world_for(env, world)
        self.env, self.episode_index = env, episode_index
        self.update = SceneUpdate()
        self.world = self.update.entities.add(id="world", frame_id="world")
        x0, x1, y0, y1 = world["arena"]
        border = self.world.lines.add(type=1, thickness=0.01)  # LINE_LOOP
        _colour(border.color, (0.2, 0.2, 0.2), 1.0)
        border.pose.orientation.w = 1.0
        for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1)):
            border.points.add(x=x, y=y, z=0.0)
        for zone in world["zones"]:
            _disc(
                self.world, zone["center"], zone["radius"], ZONE_COLOURS.get(zone["name"], (0.5, 0.5, 0.5)), 0.35, 0.002
            )
        self.label = self.world.texts.add(font_size=14.0, billboard=True, scale_invariant=True)
        _place(self.label.pose, (x0, y1 + 0.1), 0.0)
        _colour(self.label.color, (0.1, 0.1, 0.1), 1.0)

        self.robots = self.update.entities.add(id="robots", frame_id="world")
        disc = scene_of(env).disc_capability
        self.discs = (
            [_disc(self.robots, (0.0, 0.0), float(c[disc]), ROBOT_COLOUR, 0.15, 0.004) for c in capabilities]
            if disc is not None
            else []
        )
        self.spheres, self.texts = [], []
        for i in range(len(capabilities)):
            sphere = self.robots.spheres.add()
            sphere.size.x = sphere.size.y = sphere.size.z = 2 * ROBOT_RADIUS
            sphere.pose.orientation.w = 1.0
            text = self.robots.texts.add(text=str(i), font_size=12.0, billboard=True, scale_invariant=True)
            text.pose.orientation.w = 1.0
            _colour(text.color, (0.0, 0.0, 0.0), 1.0)
            self.spheres.append(sphere)
            self.texts.append(text)

    def frame(
        self, log_time: int, step: int, positions: Sequence[Sequence[float]], loads: Sequence[Sequence[float]]
    ) -> bytes:
        """The serialised update at ``log_time``: robots at ``positions`` (N x 2), coloured by ``loads``."""
        seconds, nanos = divmod(log_time, 1_000_000_000)
        for entity in (self.world, self.robots):
            entity.timestamp.seconds, entity.timestamp.nanos = seconds, nanos
        self.label.text = f"episode {self.episode_index}  step {step}"
        for i, xy in enumerate(positions):
            _place(self.spheres[i].pose, xy, ROBOT_RADIUS)
            _place(self.texts[i].pose, xy, 3 * ROBOT_RADIUS)
            _colour(self.spheres[i].color, robot_colour(self.env, loads[i] if loads else ()), 1.0)
            if extra := extra_state(self.env, loads[i] if loads else ()):  # a declared state's value, by the id
                self.texts[i].text = f"{i} ({', '.join(f'{v:.2f}' for v in extra)})"
            if self.discs:
                _place(self.discs[i].pose, xy, 0.002)
        return self.update.SerializeToString()


def _place(pose: Any, xy: Sequence[float], z: float) -> None:
    pose.position.x, pose.position.y, pose.position.z = round(xy[0], 4), round(xy[1], 4), z
    pose.orientation.w = 1.0


def _disc(
    entity: Any, centre: Sequence[float], radius: float, rgb: tuple[float, float, float], alpha: float, height: float
) -> Any:
    """A flat translucent cylinder of diameter 2r: a sensing disc or a zone."""
    disc = entity.cylinders.add(bottom_scale=1.0, top_scale=1.0)
    _place(disc.pose, centre, height / 2)
    disc.size.x = disc.size.y = round(2 * radius, 4)
    disc.size.z = height
    _colour(disc.color, rgb, alpha)
    return disc


def _colour(colour: Any, rgb: tuple[float, float, float], alpha: float) -> None:
    colour.r, colour.g, colour.b = rgb
    colour.a = alpha
