"""``capcli replay``: draw one evaluation episode from its MCAP file alone (matplotlib).

``.png``: arena, zones, each robot's trail and final position (HSN: with its sensing disc;
HMT: coloured by what it carries). ``.gif``: the same, animated step by step.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from capcli import stopping
from capcli.errors import UserError

FORMATS = (".png", ".gif")
FPS = 8
DPI = {".png": 110, ".gif": 72}


def _register_plugins(run: Any) -> None:
    """A plugin's env draws with its own scene: register what the run's run.json records (a file beside a
    config folder); an installed plugin is found by name. One that is gone draws generically."""
    from capcli import registry

    try:
        registry.load_recorded(run.read_run_json())
    except UserError:
        pass


def _check_split(split: str) -> None:
    """A split is a name (``new-teams``, or with its variant: ``new-teams@comm_radius=0.6``), never a path: a
    ``../`` in it would read another run's file (issue 29 §6)."""
    from capcli.specs import SPLITS
    from capcli.store.folder_names import parse_eval_name

    parsed = parse_eval_name(split)
    if parsed is None or parsed[0] not in SPLITS:
        raise UserError(f"--split {split!r} is not a split: give one of {', '.join(SPLITS)} (or one with its "
                        "evaluation variant, e.g. new-teams@comm_radius=0.6, as eval/ names its files)")


def replay_episode(run_dir: Path, split: str, episode: int, out: Path) -> Path:
    from capcli.store.atomic import publish
    from capcli.store.episodes import iter_steps, read_metadata, read_summaries
    from capcli.store.runs import RunDir

    run, out = RunDir(Path(run_dir)), Path(out)
    if out.suffix.lower() not in FORMATS:
        raise UserError(f"--out must end in .png (final frame and trails) or .gif (animation), got {out.name!r}")
    if not run.path.is_dir():
        raise UserError(
            f"{run.path} does not exist; give a run folder STORE/<experiment>/<env>/<arch>/seed_<k> "
            "(`capcli runs` lists them)"
        )
    _check_split(split)
    _register_plugins(run)
    path = run.eval_path(split)
    if not path.is_file():
        held = sorted(p.stem for p in run.eval_dir.glob("*.mcap")) if run.eval_dir.is_dir() else []
        hint = f"this run has: {', '.join(held)}" if held else f"run `capcli evaluate --split {split}` first"
        raise UserError(f"{path} does not exist; {hint}")
    meta = read_metadata(path)
    summary = next((s for s in read_summaries(path) if s.get("episode_index") == episode), None)
    if summary is None:
        raise UserError(
            f"{path}: no episode {episode} (episodes are numbered 0..{int(meta.get('num_episodes', 1)) - 1})"
        )
    if problem := _summary_problem(summary) or _world_problem(meta.get("world")):
        raise UserError(f"{path}: episode {episode} cannot be drawn: {problem}, not what capcli writes; re-run "
                        "the evaluation with --force")
    steps = list(iter_steps(path, episode))
    if len(steps) != summary["steps"] + 1:
        raise UserError(f"{path}: episode {episode} has no per-step record (written without /state)")
    try:
        frames = Frames(
            positions=np.stack([s["positions"] for s in steps]).astype(np.float64),
            loads=np.stack([s["loads"] for s in steps]).astype(np.float64),
            capabilities=np.asarray(summary["capabilities"], dtype=np.float64),
        )
    except (KeyError, TypeError, ValueError) as err:  # a hand-made file: ragged or missing per-step values
        raise UserError(f"{path}: episode {episode}'s per-step records are not what capcli writes "
                        f"({type(err).__name__}: {err}); re-run the evaluation with --force") from None
    title = _title(meta, summary)
    tmp: Path | None = None
    try:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            with stopping.postponed():  # a Ctrl-C inside mkstemp must not leave a file without a name
                fd, name = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=out.suffix, dir=out.parent)
                os.close(fd)
                tmp = Path(name)
        except OSError as err:
            raise UserError(f"cannot write {out}: {err.strerror or err} (in {err.filename or out.parent}); choose "
                            "another --out") from None
        draw(meta.get("env", ""), meta.get("world"), frames, title, tmp, animate=out.suffix.lower() == ".gif")
        publish(tmp, out)
    except OSError as err:
        raise UserError(f"cannot write {out}: {err.strerror or err}; choose another --out") from None
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    return out


_SUMMARY_FIELDS: dict[str, type | tuple[type, ...]] = {
    "steps": int, "team_index": int, "team_size": int, "return": (int, float), "log_time_start": int,
    "log_time_end": int, "capabilities": list}


def _summary_problem(summary: dict[str, Any]) -> str:
    """'' when the fields replay reads are there with their types, else the first that is not."""
    for key, kind in _SUMMARY_FIELDS.items():
        value = summary.get(key)
        if key not in summary:
            return f"its /episode summary has no {key!r}"
        if not isinstance(value, kind) or isinstance(value, bool):
            return f"its /episode summary has {key}={value!r}"
    return ""


def _world_problem(world: Any) -> str:
    """'' when the metadata's world (arena x0, x1, y0, y1 and zones) can be drawn, or is absent (older files
    take the env's own), else what is wrong."""
    if not world:
        return ""
    arena = world.get("arena")

    def numbers(value: Any, n: int) -> bool:  # finite and of a size a figure can hold (1e308 overflows it)
        return (isinstance(value, list) and len(value) == n
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) < 1e6 for v in value))

    if not numbers(arena, 4):
        return f"its metadata has world.arena={arena!r} (4 finite numbers in metres: x0, x1, y0, y1)"
    if not (arena[0] < arena[1] and arena[2] < arena[3]):
        return f"its metadata has world.arena={arena!r} (x0 < x1 and y0 < y1)"
    zones = world.get("zones", [])
    if not isinstance(zones, list) or not all(isinstance(z, dict) and isinstance(z.get("name"), str)
                                              and numbers(z.get("center"), 2) and numbers([z.get("radius")], 1)
                                              for z in zones):
        return f"its metadata has world.zones={str(zones)[:80]!r} (each a name, a center [x, y] and a radius)"
    return ""


class Frames:
    """An episode's positions ``(T+1, N, 2)``, loads ``(T+1, N, K)`` and capabilities ``(N, C)``."""

    def __init__(self, positions: np.ndarray, loads: np.ndarray, capabilities: np.ndarray) -> None:
        self.positions, self.loads, self.capabilities = positions, loads, capabilities

    @property
    def num_steps(self) -> int:
        return self.positions.shape[0] - 1


def _title(meta: dict[str, Any], summary: dict[str, Any]) -> str:
    who = f"{meta.get('env', '?')} / {meta.get('arch', '?')} / seed {meta.get('seed', '?')}"
    head = f"{who} - {summary.get('split', meta.get('split'))} episode {summary['episode_index']}"
    facts = [f"team {summary['team_index']} of {summary['team_size']} robots", f"return {summary['return']:.2f}",
             f"{summary['steps']} steps"]
    if "connected_final" in summary:
        facts += [f"overlap {summary['overlap']:.3f}", "connected" if summary["connected_final"] else "not connected"]
    if "quota_met" in summary:
        facts.append(f"quota {summary.get('quota_lumber')} L / {summary.get('quota_concrete')} C "
                     + ("met" if summary["quota_met"] else "not met"))
    return head + "\n" + ", ".join(facts)


def draw(env: str, world: dict[str, Any] | None, frames: Frames, title: str, out: Path, animate: bool) -> None:
    """Render to ``out``: the last frame with full trails, or (``animate``) every frame as a GIF."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle

    from capcli.store.episodes.scene import ZONE_COLOURS, robot_colour, scene_of, world_for

    world = world_for(env, world)
    x0, x1, y0, y1 = world["arena"]
    n = frames.positions.shape[1]
    fig = Figure(figsize=(7.5, 7.5 * (y1 - y0 + 0.5) / (x1 - x0 + 0.3)), dpi=DPI[".gif" if animate else ".png"])
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_xlim(x0 - 0.15, x1 + 0.15)
    ax.set_ylim(y0 - 0.15, y1 + 0.15)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.5, ec="0.2"))
    for zone in world["zones"]:
        colour = ZONE_COLOURS.get(zone["name"], (0.5, 0.5, 0.5))
        ax.add_patch(Circle(zone["center"], zone["radius"], color=colour, alpha=0.3, lw=0))
        ax.annotate(zone["name"], zone["center"], ha="center", va="center", fontsize=8, color="0.15")
    palette = [f"C{i % 10}" for i in range(n)]
    trails = [ax.plot([], [], "-", color=palette[i], lw=1.2, alpha=0.8)[0] for i in range(n)]
    starts = ax.scatter(frames.positions[0, :, 0], frames.positions[0, :, 1], s=18, marker="x", c=palette, zorder=3)
    starts.set_label("start")
    discs = []
    scene = scene_of(env)
    if scene.disc_capability is not None:
        for i in range(n):
            radius = float(frames.capabilities[i, scene.disc_capability])
            disc = Circle((0, 0), radius, color=palette[i], alpha=0.15, lw=1)
            ax.add_patch(disc)
            discs.append(disc)
    robots = ax.scatter(np.zeros(n), np.zeros(n), s=140, edgecolors=palette, linewidths=2, zorder=4)
    labels = [ax.annotate(_robot_label(scene, i, frames.capabilities[i]), (0, 0), xytext=(6, 6),
                          textcoords="offset points", fontsize=7) for i in range(n)]
    step_text = ax.text(x0, y0 - 0.12, "", fontsize=8)

    def show(t: int) -> list[Any]:
        xy = frames.positions[t]
        for i in range(n):
            trails[i].set_data(frames.positions[: t + 1, i, 0], frames.positions[: t + 1, i, 1])
            labels[i].xy = tuple(xy[i])
        for disc, centre in zip(discs, xy):
            disc.center = tuple(centre)
        robots.set_offsets(xy)
        robots.set_facecolor([_fill(env, scene, palette[i], load, robot_colour)
                               for i, load in enumerate(frames.loads[t])])
        step_text.set_text(f"step {t}/{frames.num_steps}" + (_load_key() if scene.load_colours else ""))
        return [*trails, *discs, robots, *labels, step_text]

    if animate:
        _save_gif(fig, [*trails, *discs, robots, *labels, step_text], show, frames.num_steps + 1, out)
    else:
        show(frames.num_steps)
        fig.savefig(out, format="png", bbox_inches="tight")


def _save_gif(fig: Any, moving: list[Any], show: Any, count: int, out: Path) -> None:
    """Draw the static parts once, then per frame only the moving artists over a copy of them (blitting),
    and hand the pixels straight to Pillow with one shared palette: seconds, not a full redraw per frame."""
    from PIL import Image

    for artist in moving:
        artist.set_animated(True)
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    images = []
    for t in range(count):
        canvas.restore_region(background)
        for artist in show(t):
            fig.draw_artist(artist)
        images.append(Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3].copy()))
    # one palette for every frame (from the last, which holds every trail), so colours do not flicker
    palette = images[-1].quantize(colors=255, method=Image.Quantize.MEDIANCUT)
    frames = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    frames[0].save(out, format="GIF", save_all=True, append_images=frames[1:], duration=round(1000 / FPS), loop=0)


def _robot_label(scene: Any, i: int, capability: np.ndarray) -> str:
    """``i (r 0.25)`` (HSN), ``i (L 0.10, C 0.90)`` (HMT): the id and the capability, named by the env's scene
    (a plugin's env without names: the values alone)."""
    names = scene.label_names
    values = [f"{names[k]} {v:.2f}" if k < len(names) else f"{v:.2f}" for k, v in enumerate(capability)]
    return f"{i} ({', '.join(values)})"


def _fill(env: str, scene: Any, own: str, load: np.ndarray, robot_colour: Any) -> Any:
    """Robots in their own colour; an env whose scene colours loads (HMT) fills them with what they carry
    (white: nothing)."""
    if not scene.load_colours:
        return own
    return robot_colour(env, load) if load.size and load.max() > 0 else "white"


def _load_key() -> str:
    return "   robot fill: brown = lumber, grey = concrete, white = empty"
