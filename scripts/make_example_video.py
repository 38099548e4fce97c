"""Make ``examples/track.mp4``: the example video of ``fv-runtime track`` (docs/tracking.md).

    python scripts/make_example_video.py [--out examples/track.mp4]

Our own render of a synthetic face of the default model (ICT FaceKit's identity and expression
space, MIT): :func:`fv_training.synth.talking_video.make_talking_video` with seed
:data:`EXAMPLE_SEED`, :data:`FRAMES` frames of 384 x 288 at 30 frames/s, the head turning +-40
degrees while talking, smiling and blinking, light camera noise; MPEG-4 part 2 (``mp4v``), which
every OpenCV build writes and reads. Deterministic: the same seed gives the same frames, so
``scripts/make_track_pictures.py`` renders the truth again to plot against.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from fv_runtime.model import FaceModel
from fv_training.synth.synthetic_video import write_video
from fv_training.synth.talking_video import make_talking_video

log = logging.getLogger("make_example_video")
EXAMPLE_SEED, FRAMES, WIDTH, HEIGHT, NOISE = 7, 90, 384, 288, 1.0


def example_video(model):
    """The example's :class:`~fv_training.synth.talking_video.TalkingVideo` (never still)."""
    return make_talking_video(model, FRAMES, WIDTH, HEIGHT, seed=EXAMPLE_SEED, still_from=1.0, noise=NOISE)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "examples" / "track.mp4")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    video = example_video(FaceModel.load())
    write_video(video, args.out)
    log.info("wrote %s: %d frames of %d x %d, %.0f kB", args.out, FRAMES, WIDTH, HEIGHT,
             args.out.stat().st_size / 1024)
    return 0


if __name__ == "__main__":
    sys.exit(main())
