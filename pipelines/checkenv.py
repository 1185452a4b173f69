"""Post-install check: the pinned stack imports and only the headless OpenCV is installed."""

from __future__ import annotations

import sys
from importlib import metadata


def main() -> int:
    problems: list[str] = []
    installed = {dist.metadata["Name"].lower() for dist in metadata.distributions()}
    for gui_build in ("opencv-python", "opencv-contrib-python"):
        if gui_build in installed:
            problems.append(f"{gui_build} is installed; only opencv-python-headless is wanted")
    if "opencv-python-headless" not in installed:
        problems.append("opencv-python-headless is missing")
    import numpy
    import torch

    if not numpy.__version__.startswith("1."):
        problems.append(f"numpy {numpy.__version__}: nuscenes-devkit needs numpy < 2")
    if torch.version.cuda is not None:
        problems.append(f"torch {torch.__version__} is a CUDA build; the CPU build is wanted")
    import av2.map.map_api  # noqa: F401
    import cv2  # noqa: F401
    import nuscenes.map_expansion.map_api  # noqa: F401
    import pyarrow
    import shapely

    for problem in problems:
        sys.stderr.write(f"checkenv: {problem}\n")
    if not problems:
        sys.stdout.write(
            f"checkenv: ok (numpy {numpy.__version__}, pyarrow {pyarrow.__version__}, shapely {shapely.__version__}, "
            f"torch {torch.__version__}, cv2 headless)\n"
        )
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
