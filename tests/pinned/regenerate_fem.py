"""Regenerate ``correct_fem_example.json`` (run on purpose, after a change of the FEM engine
that moves its numbers — the mesher, the solve — within its verified accuracy; review the
diff before committing). ~5 min on 2 cores with a cold cache (the default-mesh pin).

    python tests/pinned/regenerate_fem.py
"""

import json
import sys
import tempfile
from pathlib import Path

from labcore.commands.cli import main

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = str(ROOT / "labcore/data/reference_samples.csv")


def summarise(r: dict) -> dict:
    c = r["correction"]
    return {"sample": r["sample"], "family": r["family"], "cavity": r["cavity"], "params": r["params"], "bic": r["bic"],
            "iterations": c["iterations"], "scales": c.get("scales", {}), "force_ratios": c.get("force_ratios", {}),
            "pinned_axes": c.get("pinned_axes", []), "error": c["error"], "kept": c["kept"],
            "fit_before": c.get("fit_before"), "fit_after": c.get("fit_after")}


def run(args: list[str]) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "correct.json"
        if main(["correct", *args, "--out", str(out)]) != 0:
            sys.exit("correct failed")
        return [summarise(r) for r in json.loads(out.read_text())["results"]]


def sphere_only(folder: Path) -> str:
    lines = (ROOT / "labcore/data/g20_centre_medians.csv").read_text().splitlines()
    data = folder / "sphere.csv"
    data.write_text("\n".join([lines[0], *[ln for ln in lines if ln.startswith("M_sphere,")]]) + "\n")
    return str(data)


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        sphere = run([sphere_only(Path(tmp)), "--samples", SAMPLES, "--model", "influence", "--mesh-scale", "2",
                      "--workers", "1"])
    pins = {"default_mesh": run(["--model", "influence"]), "sphere_mesh_scale_2": sphere}
    path = Path(__file__).with_name("correct_fem_example.json")
    path.write_text(json.dumps(pins, indent=1) + "\n")
