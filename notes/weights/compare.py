"""Candidate vs shipped, per image, from judge.sh's `mafnet eval` results (issue 3).

    .venv/bin/python notes/weights/compare.py [JUDGE_DIR]      # default /tmp/judge

Per set: the pooled EPE of both, on how many images the candidate is better / worse, and the images that
moved the pooled EPE most (a pooled loss carried by one failed scene reads differently from a broad one);
then the model card's rows (EPE, Bad-1/2/3, density, ms) of candidate, shipped and the OpenCV baselines.
"""
import json
import sys
from pathlib import Path

judge = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/judge")


def method(path: Path, prefix: str = "MAFNet") -> dict | None:
    """The entry of the first method in a `mafnet eval` results.json whose name starts with ``prefix``."""
    methods = json.loads(path.read_text())["methods"]
    return next((v for k, v in methods.items() if k.startswith(prefix)), None)


def row(label: str, m: dict) -> str:
    s = m["summary"]
    return (f"  {label:9s} | {s['epe']:.3f} | {s['bad1']:.2f} | {s['bad2']:.2f} | {s['bad3']:.2f} | "
            f"{s['density']:.1f} | {s['ms']:.0f} |")


for name in ("synthetic-photo", "synthetic-layered", "real-motorcycle"):
    cand, shipped = method(judge / "cand" / name / "results.json"), method(judge / "shipped" / name / "results.json")
    pixels = sum(x["count"] for x in cand["per_image"])
    moves = sorted(((c["epe"] - s["epe"]) * c["count"] / pixels, i, s["epe"], c["epe"])
                   for i, (c, s) in enumerate(zip(cand["per_image"], shipped["per_image"])))
    better, worse = sum(m[0] < 0 for m in moves), sum(m[0] > 0 for m in moves)
    print(f"{name}: EPE {shipped['summary']['epe']:.3f} -> {cand['summary']['epe']:.3f} px; candidate better on "
          f"{better}, worse on {worse} of {len(moves)} images")
    for share, i, s, c in moves[:2] + moves[-2:] if len(moves) > 4 else moves:
        print(f"  image {i}: {s:.2f} -> {c:.2f} px ({share:+.3f} px of the pooled EPE)")

print("rows: EPE | Bad-1 | Bad-2 | Bad-3 | density | ms")
for name in ("synthetic-photo", "synthetic-layered", "real-motorcycle", "real-dense"):
    cand = judge / "cand" / name / "results.json"
    if not cand.exists():
        continue
    print(name)
    print(row("candidate", method(cand)))
    if (judge / "shipped" / name / "results.json").exists():
        print(row("shipped", method(judge / "shipped" / name / "results.json")))
    for prefix in ("OpenCV SGBM", "OpenCV BM"):
        if baseline := method(cand, prefix):
            print(row(prefix[7:], baseline))
