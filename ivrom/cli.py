"""The ``ivrom`` command line: parsing at the edge, one-line errors, exit status 2 on bad input."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Callable, Sequence

import numpy as np

from ivrom.atomic import check_writable
from ivrom.errors import InputError

__all__ = ["add_scene_arguments", "check_writable", "main", "scene_from_args"]


def add_scene_arguments(parser: argparse.ArgumentParser, *, optional: bool = False) -> None:
    """The scene positional (a built-in name or a TOML path) and repeatable ``--set`` overrides."""
    if optional:
        parser.add_argument("scene", nargs="?", default="phantom", help="scene name or .toml path")
    else:
        parser.add_argument("scene", help="built-in scene name (see `ivrom scenes`) or .toml path")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene key in dotted TOML syntax, e.g. --set ivrom.w_direct=0",
    )
    parser.add_argument(
        "--volume",
        metavar="FILE",
        help="volume file or DICOM directory (.npy .npz .nii .nii.gz .nrrd .nhdr .raw, DICOM "
        "folder): sets volume.source, with the file's own spacing, before any --set",
    )


def scene_from_args(args: argparse.Namespace):
    """Load the scene named on the command line with its overrides (``--volume`` first)."""
    from ivrom.scene import load_scene

    if not getattr(args, "volume", None):
        return load_scene(args.scene, args.overrides)
    # The file replaces the scene's volume: its own spacing (not the scene's) unless --set gives
    # one, and the scene takes the file's name.
    path = os.path.abspath(os.path.expanduser(args.volume))
    scene = load_scene(args.scene)
    scene = scene.replace(
        volume=dataclasses.replace(scene.volume, source=path, spacing=None),
        name=os.path.basename(path.rstrip(os.sep)).split(".")[0] or scene.name,
    )
    return scene.with_overrides(args.overrides)


def _cmd_presets(args: argparse.Namespace) -> int:
    from ivrom.presets import PRESETS

    for p in PRESETS.values():
        unit = "percentile" if p.relative else "HU"
        print(f"{p.name}: {p.about}")
        for x, s, a in zip(p.values, p.sigma_t, p.albedo, strict=True):
            rgb = ", ".join(f"{c:.2f}" for c in a)
            print(f"  {unit} {x:8g}  sigma_t {s:6g} /mm  albedo ({rgb})")
    return 0


def _cmd_scenes(args: argparse.Namespace) -> int:
    from ivrom.scene import builtin_scenes

    for name, about in builtin_scenes().items():
        print(f"{name:10s} {about}")
    return 0


def _cmd_scene(args: argparse.Namespace) -> int:
    scene = scene_from_args(args)
    sys.stdout.write(scene.to_toml())
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from ivrom import __version__
    from ivrom.exr import write_exr
    from ivrom.preview import white_radiance, write_png
    from ivrom.render import MODELS, render

    if args.model not in MODELS:
        raise InputError(f"unknown model {args.model!r} (choose from {', '.join(MODELS)})")
    scene = scene_from_args(args)
    out = check_writable(args.output or f"{scene.name}_{args.model}.exr")
    png = check_writable(args.png) if args.png else None
    r = render(scene, args.model)
    provenance = {
        "model": r.model,
        "light_mode": r.light_mode,
        "scene": scene.name,
        "scene_toml": scene.to_toml(),
        "scene_hash": scene.content_hash(),
        "version": __version__,
        "preprocess_s": r.preprocess_s,
        "render_s": r.render_s,
    }
    channels = {c: r.image[..., i] for i, c in enumerate("RGB")}
    for part in ("direct", "indirect"):
        img = getattr(r, part)
        channels.update({f"{part}.{c}": img[..., i] for i, c in enumerate("RGB")})
    write_exr(out, channels, {"ivrom": provenance})
    if png is not None:
        write_png(png, r.image, white_radiance(scene), args.stops)
    if args.json:
        print(
            json.dumps(
                {
                    "model": r.model,
                    "output": str(out),
                    "width": int(r.image.shape[1]),
                    "height": int(r.image.shape[0]),
                    "mean_rgb": [float(x) for x in r.image.reshape(-1, 3).mean(axis=0)],
                    "preprocess_s": r.preprocess_s,
                    "render_s": r.render_s,
                }
            )
        )
    else:
        print(f"wrote {out}" + (f" and {png}" if png else ""), file=sys.stderr)
    return 0


def _parser() -> argparse.ArgumentParser:
    from ivrom import __version__

    p = argparse.ArgumentParser(
        prog="ivrom",
        description="IVROM Shear-Warp volume rendering measured against Mitsuba 3 path tracing.",
    )
    p.add_argument("--version", action="version", version=f"ivrom {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("scenes", help="list the built-in scenes")
    s.set_defaults(func=_cmd_scenes)

    s = sub.add_parser("presets", help="list the transfer-function presets and their points")
    s.set_defaults(func=_cmd_presets)

    s = sub.add_parser("scene", help="print a scene's full TOML (to copy and edit)")
    add_scene_arguments(s)
    s.set_defaults(func=_cmd_scene)

    s = sub.add_parser("render", help="render a scene with IVROM to an EXR (and a PNG preview)")
    add_scene_arguments(s)
    s.add_argument(
        "--model", default="ivrom", help="absorption, blinn-phong, direct, indirect, ivrom"
    )
    s.add_argument("-o", "--output", help="EXR path (default: SCENE_MODEL.exr)")
    s.add_argument("--png", help="also write an sRGB preview PNG")
    s.add_argument("--stops", type=float, default=0.0, help="preview exposure in stops")
    s.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    s.set_defaults(func=_cmd_render)

    for register in _extensions():
        register(sub)
    return p


def _extensions() -> list[Callable]:
    """Sub-commands from the other packages, registered if present."""
    found = []
    for module, name in (
        ("reference.cli", "add_reference_commands"),
        ("experiments.cli", "add_experiment_commands"),
    ):
        try:
            mod = __import__(module, fromlist=[name])
        except ModuleNotFoundError as e:
            if e.name and module.startswith(e.name):
                continue
            raise
        found.append(getattr(mod, name))
    return found


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ivrom`` console script."""
    args = _parser().parse_args(argv)
    try:
        with np.errstate(over="ignore", under="ignore"):
            return int(args.func(args) or 0)
    except InputError as e:
        print(f"ivrom: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ivrom: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of stdout went away (`ivrom presets | head`): stop quietly, as cat does.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
