#!/usr/bin/env bash
# Checks deploy/ offline: the Kubernetes manifests against the API schemas
# (kubernetes-validate, strict: unknown fields are errors; in a venv cached outside the
# work tree, keyed by the pinned version; the ServiceMonitor is a CRD of the
# Prometheus Operator whose schema the validator does not carry, so it is only
# parsed), and the Grafana dashboard: valid JSON whose every descrl_* metric is one
# the services export (named in the Rust sources).
# Usage: deploy/validate.sh
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
here="$root/deploy/k8s"
venv="$("$root/scripts/cached-venv.sh" k8s-validate "kubernetes-validate==1.37.0")"
"$venv/bin/kubernetes-validate" --strict --quiet -k 1.30.0 \
  "$here/learner.yaml" "$here/teacher.yaml" "$here/actors.yaml"
"$venv/bin/python" -c 'import sys, yaml; [list(yaml.safe_load_all(open(f))) for f in sys.argv[1:]]' \
  "$here/servicemonitor.yaml"
echo "deploy/k8s: learner.yaml teacher.yaml actors.yaml valid (Kubernetes 1.30, strict); servicemonitor.yaml parses"
"$venv/bin/python" - "$root" <<'PY'
import json, pathlib, re, sys
root = pathlib.Path(sys.argv[1])
dash = json.loads((root / "deploy/grafana/descrl.json").read_text())
src = "\n".join(p.read_text() for p in root.glob("*/src/**/*.rs"))
exported = set(re.findall(r'"(descrl_[a-z_]+)"', src))
exported |= {"descrl_eval_" + k for k in ("sr", "spl", "sna", "dtg", "sws")}  # eval.rs: format!
used = {m for p in dash["panels"] for t in p["targets"] for m in re.findall(r"descrl_[a-z_]+", t["expr"])}
missing = sorted(used - exported)
if missing:
    sys.exit(f"deploy/grafana/descrl.json: metrics no service exports: {missing}")
print(f"deploy/grafana: {len(dash['panels'])} panels over {len(used)} metrics, all exported")
PY
