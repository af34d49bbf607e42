"""Print the precision sweep of test/test_precision.py as a table: max |error| per group and quantity.

    .venv/bin/python scripts/precision_table.py

The same angles, axes and mpmath reference as the tests (which assert the bounds); this prints the measured values.
"""
import sys, numpy as np
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent.parent / "test"))
import test_precision as tp, mp_reference as ref
rows = {}
for c in tp.CASES:
    G = tp.GROUP_CLASSES[c.group]; tau = c.tau if hasattr(c, "tau") else None
    e = c.reference()
    X = G.exp(c.tau)
    errs = {"exp": np.abs(X.matrix() - e["matrix"]).max()}
    for f in tp.JACOBIANS:
        errs[f] = np.abs(getattr(G, f)(c.tau) - e[f]).max()
    if c.label != "pi":
        errs["log_exp" + ("_pi-1e-8" if c.label == "pi-1e-08" else "")] = np.abs(X.log() - c.tau).max()
    for k, v in errs.items():
        key = (c.group, k)
        rows[key] = max(rows.get(key, 0.0), v)
groups = ["SO2", "SE2", "SO3", "SE3"]
keys = ["exp", "jr", "jl", "jr_inv", "jl_inv", "log_exp", "log_exp_pi-1e-8"]
print("| quantity | bound | " + " | ".join(groups) + " |")
print("|---|---|" + "---|" * len(groups))
bounds = {"exp": "1e-13", "jr": "1e-13", "jl": "1e-13", "jr_inv": "1e-13", "jl_inv": "1e-13", "log_exp": "1e-12", "log_exp_pi-1e-8": "1e-8"}
for k in keys:
    print(f"| {k} | {bounds[k]} | " + " | ".join(f"{rows.get((g, k), float('nan')):.1e}" for g in groups) + " |")
