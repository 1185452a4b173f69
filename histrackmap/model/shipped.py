"""The trained demo networks that ship in the package (`make train-demo` writes them).

`histrackmap/model/weights/demo-<dataset>.safetensors` with its JSON sidecar (how it was made:
training data fingerprint, schedule, seed, threads, code digest, the first steps' losses, the
validation curve) and `.learning.json` (loss and validation curves): one tiny network per camera
rig, trained on the demo's train split by the pipeline's `train` stage.
"""

from __future__ import annotations

from pathlib import Path

WEIGHTS_FOLDER = Path(__file__).resolve().parent / "weights"


def demo_checkpoint_name(dataset: str) -> str:
    return f"demo-{dataset}.safetensors"


def demo_checkpoint(dataset: str) -> Path:
    """The shipped demo checkpoint of `dataset` ('nuscenes' or 'av2'); FileNotFoundError if absent."""
    path = WEIGHTS_FOLDER / demo_checkpoint_name(dataset)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no shipped demo network for {dataset} (run `make train-demo`)")
    return path


__all__ = ["WEIGHTS_FOLDER", "demo_checkpoint", "demo_checkpoint_name"]
