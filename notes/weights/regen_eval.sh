#!/usr/bin/env bash
# Regenerate notes/eval/*.{md,json} for newly shipped weights (step 3 of shipping; ~3-5 min, pause training first):
#   bash notes/weights/regen_eval.sh VERSION        e.g. bash notes/weights/regen_eval.sh 1.8
# Runs `mafnet eval --dataset NAME` (shipped weights + OpenCV baselines) on the three sets the model card
# reports (SETS="a b" for fewer) and writes their tables with the method named "MAFNet vVERSION (shipped)" and repo-relative paths.
set -eu
VERSION=$1
PY=.venv/bin/python
T=${REGEN:-/tmp/regen_eval}
rm -rf $T && mkdir -p $T
for n in ${SETS:-synthetic-photo synthetic-layered real-motorcycle}; do
  $PY -m mafnet_ros.cli eval --dataset $n --out $T/$n
  $PY - "$T/$n" "notes/eval/$n" "$VERSION" <<'PY'
import json, pathlib, sys
src, dst, version = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]
root = str(pathlib.Path.cwd()) + "/"
name = f"MAFNet v{version} (shipped)"
md = (src / "results.md").read_text().replace("MAFNet (mafnet.pt)", name).replace(root, "")
d = json.loads((src / "results.json").read_text())
d["methods"] = {(name if k == "MAFNet (mafnet.pt)" else k): v for k, v in d["methods"].items()}
assert name in md and name in d["methods"], f"no 'MAFNet (mafnet.pt)' row in {src}: notes/eval left as it was"
if isinstance(d.get("checkpoint"), str):
    d["checkpoint"] = d["checkpoint"].replace(root, "")
pathlib.Path(dst + ".md").write_text(md)
pathlib.Path(dst + ".json").write_text(json.dumps(d, indent=1) + "\n")
PY
done
git diff --stat notes/eval
