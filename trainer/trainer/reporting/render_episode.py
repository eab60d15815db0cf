"""``python -m trainer.render_episode --bag B --out episode.mp4 [--sheet sheet.png]``.

Renders one episode of a recorded (``ros2 run trainer record``, ``trainer.live.live_eval``) or
collected (``python -m trainer.collect``) bag as a video, one frame per tick: the bird's-eye
view with routes, vehicles, risk and S2's traffic beside each agent's camera (and the attacked
or adversarial frame when the bag has one), with actions and rewards as text (see
:mod:`trainer.reporting.video`). ``--episode`` picks an episode of a bag that holds several
(default: the first); ``--sheet`` also writes a PNG contact sheet. Bad input (a missing, damaged or
camera-less bag, an unwritable output) ends with a one-line error and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from trainer.bags.dataset import load_episodes
from trainer.bags.schema import EpisodeData
from trainer.errors import TrainerError
from trainer.reporting.video import VideoConfig, VideoSummary, write_sheet, write_video

__all__ = ["load_bag_episodes", "render_bag", "main"]

_LOG = logging.getLogger(__name__)


def load_bag_episodes(bag: str | os.PathLike[str]) -> list[EpisodeData]:
    """Every episode of a bag, with the attacked frames kept (for videos)."""
    episodes = load_episodes(bag, attacked_frames=True).episodes
    if not episodes:
        raise TrainerError(f"{bag}: no complete episode in the bag (nothing to render)")
    return episodes


def render_bag(bag: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
               max_episodes: int, prefix: str = "", config: VideoConfig | None = None
               ) -> list[VideoSummary]:
    """Write ``<prefix>episode<k>.mp4`` under ``out_dir`` for the first ``max_episodes``
    episodes of ``bag``."""
    target = Path(out_dir)
    target.mkdir(parents=True, exist_ok=True)
    done = []
    for ep in load_bag_episodes(bag)[:max_episodes]:
        path = target / f"{prefix}episode{ep.episode}.mp4"
        done.append(write_video(ep, path, config, label=f"{Path(bag).name}"))
    return done


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; see the module docstring."""
    parser = argparse.ArgumentParser(
        prog="python -m trainer.render_episode",
        description="Render an episode of a bag as an mp4 video (one frame per tick) and, "
        "optionally, a PNG contact sheet.")
    parser.add_argument("--bag", required=True, help="bag directory or .mcap file")
    parser.add_argument("--out", required=True, help="video to write (.mp4)")
    parser.add_argument("--sheet", default=None, help="also write a contact sheet (.png)")
    parser.add_argument("--episode", type=int, default=None,
                        help="episode number in the bag (default: the first one)")
    parser.add_argument("--label", default=None, help="text for the title bar (default: the "
                        "bag's name)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        if not args.out.lower().endswith(".mp4"):
            raise TrainerError(f"--out {args.out}: give a .mp4 file name")
        episodes = load_bag_episodes(args.bag)
        if args.episode is None:
            ep = episodes[0]
        else:
            found = [e for e in episodes if e.episode == args.episode]
            if not found:
                raise TrainerError(f"{args.bag}: no episode {args.episode}; the bag has "
                                   f"{[e.episode for e in episodes]}")
            ep = found[0]
        label = args.label if args.label is not None else Path(args.bag).name
        summary = write_video(ep, args.out, label=label)
        print(f"wrote {summary.path}: {summary.frames} frames {summary.width_px}x"
              f"{summary.height_px} at 10 fps (episode {ep.episode} of {args.bag}, "
              f"{ep.scenario}, {ep.num_ticks} ticks)")
        if args.sheet:
            print(f"wrote {write_sheet(ep, args.sheet, label=label)}")
    except TrainerError as exc:
        print(f"render_episode: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"render_episode: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
