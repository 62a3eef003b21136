"""The step rules side by side: the event step (the paper's, one pore per step) against the batched
step, plain (theta = run.batch_fraction) and with the number of pores filled per step capped
(run.batch_max_pores), on the coupled reference physics to percolation: docs/step-rules.md.

    /usr/bin/python3 scripts/step_rules.py                       # N = 64 128, seeds 1-3, 2 ranks
    /usr/bin/python3 scripts/step_rules.py --sizes 64 128 256 --caps 4 16 --work output/step_rules
    /usr/bin/python3 scripts/step_rules.py --doc-only            # redo the document from the sweeps

One `hmpnm sweep` per lattice size (runs/reference.toml with lattice.n = N; the rules zipped,
times the seeds; one rank per case, so the cases of a size run side by side on the ranks given).
A rule is accepted for large lattices (issue 27's criterion) when, on every size and seed, the
saturation and P_in at percolation are within 1 % of the event step's and the invaded sets (the full
pores at percolation) have a Jaccard index >= 0.95 with the event step's.  Wall times are those of
cases that ran side by side on a shared machine: their ratios are the measure, not their values.
Sweeps continue where they stopped, so the script can be stopped and started again.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from _common import ROOT, log, markdown_table, read_run, run_sweep, sweep_rows, write_doc
from hmpnm_petsc.physics.patterns import invaded, jaccard_index

TOLERANCE, MIN_JACCARD = 0.01, 0.95


def rules(theta: float, caps: list[int]) -> list[tuple[str, str, int]]:
    """(label, run.step_rule, run.batch_max_pores) of each rule compared; the event step first."""
    return ([("event", "event", 0), (f"batched theta = {theta:g}", "batched", 0)]
            + [(f"batched theta = {theta:g}, at most {k} pores", "batched", k) for k in caps])


def sweep_file(path: str, n: int, theta: float, caps: list[int], seeds: list[int]) -> None:
    """The sweep of one lattice size: the rules zipped, times the seeds."""
    rs = rules(theta, caps)
    lines = [f'base = "{os.path.join(ROOT, "runs", "reference.toml")}"', "ranks_per_case = 1",
             f"seeds = {seeds}", "zip = true", "", "[set]", '"output.progress_seconds" = 0', f'"lattice.n" = {n}',
             f'"run.batch_fraction" = {theta!r}', "", "[vary]",
             '"run.step_rule" = [' + ", ".join(f'"{r}"' for _, r, _ in rs) + "]",
             '"run.batch_max_pores" = [' + ", ".join(str(k) for _, _, k in rs) + "]"]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def outcome(directory: str) -> dict:
    """What one run gives at percolation: saturation, P_in, the invaded set, steps, wall time [s]."""
    run = read_run(directory, fields=("final",))
    s = run["series"]
    if not run["attrs"].get("percolated", False):
        raise SystemExit(f"{directory} did not percolate")
    return {"saturation": float(s["saturation"][-1]), "p_in": float(s["p_in"][-1]),
            "invaded": invaded(run["final"]["saturation"]), "steps": int(s["step"][-1]),
            "wall": float(s["wall_time"][-1]), "solves": float(np.mean(s["active_set_iterations"])),
            "rule": run["config"]["run"]["step_rule"], "cap": int(run["config"]["run"].get("batch_max_pores", 0)),
            "seed": int(run["config"]["lattice"]["seed"])}


def measure(work: str, sizes: list[int], theta: float, caps: list[int]) -> dict:
    """Per size and rule: the seeds' deviations from the event step, steps and wall times."""
    table = {}
    for n in sizes:
        out = os.path.join(work, f"n{n}")
        runs = [outcome(os.path.join(out, row["directory"])) for row in sweep_rows(out)]
        for label, rule, cap in rules(theta, caps):
            per_seed = []
            for r in sorted((r for r in runs if r["rule"] == rule and r["cap"] == cap), key=lambda r: r["seed"]):
                ev = next(e for e in runs if e["rule"] == "event" and e["seed"] == r["seed"])
                per_seed.append({"seed": r["seed"], "dS": r["saturation"] / ev["saturation"] - 1,
                                 "dP": r["p_in"] / ev["p_in"] - 1, "jaccard": jaccard_index(r["invaded"], ev["invaded"]),
                                 "steps": r["steps"], "wall": r["wall"], "speedup": ev["wall"] / r["wall"],
                                 "solves": r["solves"]})
            table[(n, label)] = per_seed
    return table


def sensitivity(table: dict, sizes: list[int], theta: float, caps: list[int]) -> list[str]:
    """How far one seed's saturation at percolation moves when the fill order barely changes: two
    batched rules whose runs of one seed took nearly the same steps (within 1 %), and their
    largest saturation difference.  It tells what a 1 % criterion per seed can resolve."""
    labels = [label for label, rule, _ in rules(theta, caps) if rule != "event"]
    worst = None
    for n in sizes:
        for i, a in enumerate(labels):
            for b in labels[i + 1:]:
                for pa, pb in zip(table[(n, a)], table[(n, b)]):
                    if pa["steps"] == pb["steps"] or abs(pa["steps"] / pb["steps"] - 1) > 0.01:
                        continue            # the same run (a cap that never acted), or a different rule in effect
                    d = abs((1 + pa["dS"]) / (1 + pb["dS"]) - 1)
                    if worst is None or d > worst[0]:
                        worst = (d, n, a, b, pa["seed"], pa["steps"], pb["steps"])
    if worst is None:
        return []
    d, n, a, b, seed, sa, sb = worst
    return ["", f"How much one seed moves: at N = {n}, seed {seed}, \"{a}\" and \"{b}\" took {sa} and {sb} steps "
            f"(the cap acted in a few late steps only), and their saturations at percolation differ by {d:.2%}. "
            "The breakthrough of one run is sensitive to any change in the order in which pores fill, so a 1 % "
            "criterion per seed sits at that noise; the mean deviation over the seeds (signed) shows the bias "
            "of a rule apart from it."]


def document(table: dict, sizes: list[int], theta: float, caps: list[int], ranks: int,
             shared: bool = False) -> list[str]:
    lines = ["# Step rules: the event step against the batched step, plain and capped", "",
             "Generated by `scripts/step_rules.py` (do not edit by hand). The coupled reference physics "
             "(runs/reference.toml) to percolation at each lattice size N, seeds 1-3, one rank per run, "
             f"{ranks} runs side by side on this project's 2-core machine. The rules (docs/model.md section 4): "
             "the event step fills one pore per step; the batched step fills every pore whose fill time is at "
             f"most that of the pore at relative rank theta = {theta:g} among the filling pores "
             "(`run.batch_fraction`), or, capped, at most that of the K-th pore to fill (`run.batch_max_pores` = K).",
             "",
             "Each cell is over the seeds: the largest |relative deviation| of the saturation and of P_in at "
             "percolation from the event step's, the smallest Jaccard index of the invaded sets (the full pores "
             "at percolation) with the event step's, the mean number of steps, the mean pressure solves per step, "
             "and the mean speed-up in wall time over the event step (runs that shared the machine: the ratio is "
             f"the measure). A rule meets issue 27's criterion when |dS| and |dP_in| <= {TOLERANCE:.0%} and the "
             f"Jaccard index >= {MIN_JACCARD} on every size and seed.", ""]
    rows, verdict = [], {}
    for n in sizes:
        for label, _, _ in rules(theta, caps):
            per = table[(n, label)]
            if not per:
                continue
            ds = max(abs(p["dS"]) for p in per)
            dp = max(abs(p["dP"]) for p in per)
            jac = min(p["jaccard"] for p in per)
            ok = ds <= TOLERANCE and dp <= TOLERANCE and jac >= MIN_JACCARD
            verdict[label] = verdict.get(label, True) and ok
            rows.append([n, label, f"{ds:.2%}", f"{np.mean([p['dS'] for p in per]):+.2%}", f"{dp:.2%}",
                         f"{np.mean([p['dP'] for p in per]):+.2%}", f"{jac:.3f}",
                         f"{np.mean([p['steps'] for p in per]):.0f}", f"{np.mean([p['solves'] for p in per]):.2f}",
                         f"{np.mean([p['speedup'] for p in per]):.1f}", "yes" if ok else "no"])
    lines += markdown_table(["N", "rule", "max abs dS", "mean dS", "max abs dP_in", "mean dP_in", "min Jaccard", "steps",
                             "solves per step", "speed-up", "meets"], rows)
    lines += ["", "Per seed (dS, dP_in signed):", ""]
    rows = []
    for n in sizes:
        for label, _, _ in rules(theta, caps):
            for p in table[(n, label)]:
                rows.append([n, label, p["seed"], f"{p['dS']:+.3%}", f"{p['dP']:+.3%}", f"{p['jaccard']:.3f}",
                             p["steps"], f"{p['wall']:.0f}"])
    lines += markdown_table(["N", "rule", "seed", "dS", "dP_in", "Jaccard", "steps", "wall time [s]"], rows)
    lines += sensitivity(table, sizes, theta, caps)
    if shared:
        lines += ["", "The machine also ran other work during these sweeps, and not evenly: two runs that took "
                  "nearly the same steps differ in wall time by up to 1.5x here. The speed-ups are rough; the "
                  "steps and the solves per step are exact."]
    met = [label for label in verdict if verdict[label] and label != "event"]
    lines += ["", "Rules that meet the criterion on every size and seed: "
              + (", ".join(met) if met else "none") + "."]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--caps", type=int, nargs="+", default=[4, 16], help="values of run.batch_max_pores")
    ap.add_argument("--theta", type=float, default=0.1, help="run.batch_fraction of the batched rules")
    ap.add_argument("--np", type=int, default=2, help="ranks of each sweep (one per case)")
    ap.add_argument("--work", default=os.path.join(ROOT, "output", "step_rules"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "step-rules.md"))
    ap.add_argument("--doc-only", action="store_true", help="write the document from the sweeps there")
    ap.add_argument("--shared-machine", action="store_true",
                    help="say in the document that other work shared the machine during the sweeps")
    args = ap.parse_args()
    for n in args.sizes if not args.doc_only else []:
        out = os.path.join(args.work, f"n{n}")
        path = os.path.join(args.work, f"sweep_n{n}.toml")
        sweep_file(path, n, args.theta, args.caps, args.seeds)
        code = run_sweep(path, out, args.np).returncode
        if code != 0:
            sys.exit(f"the sweep of N = {n} ended with exit code {code}; see {out}")
    table = measure(args.work, args.sizes, args.theta, args.caps)
    write_doc(args.doc, document(table, args.sizes, args.theta, args.caps, args.np, args.shared_machine))
    log("done")


if __name__ == "__main__":
    main()
