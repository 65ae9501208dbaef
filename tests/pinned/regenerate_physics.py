"""Regenerate ``estimate_physics_example.json`` (run on purpose, after the surrogate table, the
shipped calibration or the physics fit changed; review the diff before committing):

    python tests/pinned/regenerate_physics.py
"""

import json
import sys
import tempfile
from pathlib import Path

from labcore.commands.cli import main

KEYS = ("sample", "family", "cavity", "params", "bic_by_family", "family_probabilities", "pyramid_orientations",
        "sphere_detection_limit_mm")
VARIANTS = {"depths_only": ["--no-mass"], "with_mass": []}  # masses are used by default (issue 20)


def run(flags) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "phys.json"
        if main(["estimate", "--model", "physics", "--out", str(out), *flags]) != 0:
            sys.exit("estimate failed")
        return [{k: r[k] for k in KEYS} for r in json.loads(out.read_text())["results"]]


if __name__ == "__main__":
    pins = {name: run(flags) for name, flags in VARIANTS.items()}
    path = Path(__file__).with_name("estimate_physics_example.json")
    path.write_text(json.dumps(pins, indent=1) + "\n")
    print(f"wrote {path}")
