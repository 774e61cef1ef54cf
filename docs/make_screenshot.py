"""Make the README's viewer screenshot from a recording.

    python docs/make_screenshot.py RECORDING.rrd [--time 1.6] [--out docs/images/viewer.png]

Runs rerun's viewer headless (no window; a software Vulkan driver such as Mesa's lavapipe is
enough), opens the recording, pauses it at ``--time`` seconds of the ``loop_time`` timeline,
gives it ``--settle`` seconds to load and draw, and saves the whole viewer as a PNG. The
recording carries its own blueprint (supervisor/recording.py), so the picture shows the
service's default layout. The viewer is rerun's own (``rerun.experimental.ViewerClient``).
"""

from __future__ import annotations

import argparse
import socket
import time
from pathlib import Path

from rerun.experimental import ViewerClient

from crguard.supervisor.recording import TIMELINE


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--time", type=float, default=1.6, help="loop time to show, s")
    ap.add_argument("--out", type=Path, default=Path("docs/images/viewer.png"))
    ap.add_argument("--settle", type=float, default=8.0, help="seconds to let it draw")
    args = ap.parse_args(argv)
    if not args.recording.is_file():
        ap.error(f"no recording at {args.recording}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    viewer = ViewerClient.spawn(headless=True, port=_free_port(), hide_welcome_screen=True)
    try:
        viewer.open(str(args.recording.resolve()))
        viewer.set_time(TIMELINE, duration=args.time, play_state="paused")
        time.sleep(args.settle)  # the software rasterizer's first frames, the toasts fading
        viewer.save_screenshot(str(args.out.resolve()))
    finally:
        viewer.quit()
    print(f"screenshot of {args.recording} at {args.time} s: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
