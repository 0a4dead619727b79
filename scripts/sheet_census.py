#!/usr/bin/env python3
"""Where the update-2 sheet check fires: its share and verdict at update 2, per scenario and seed.

    python scripts/sheet_census.py run OUT.jsonl [--groups nrho,butterfly,sky] [--seeds 1-40] [--sky-seeds 1-10]
    python scripts/sheet_census.py table OUT.jsonl [--compare GROUP=RUNS_DIR ...]

``run`` runs every case to two observations (``run_experiment(..., max_observations=2,
metric_samples=2000, config_overrides={"pgm2": {"sheet_check_mass": MASS}})``, 2,000 particles,
hpgm-refine; update 2 is that of the full run) one after the other in this process (one BLAS and
one propagator thread), and appends one JSON line per case to OUT (cases already in OUT are
skipped, so an interrupted census resumes): the update-2 step's ``sheet_mass_above``,
``sheet_replaced``, ``truth_hpd``, ``nees`` and the case's CPU time (process time, s).  Groups:
``nrho`` / ``butterfly`` / ``l2`` (the paper's sky, ``--seeds``) and ``sky`` (the NRHO in the real
sky: ephemeris dynamics, IERS frames, three epochs (UTC) x az/el and RA/Dec, ``--sky-seeds``).

``table`` prints the census per group (how many checked, fired, refused by the pool's guards, the
largest share below the threshold, CPU) and every case that fired; ``--compare GROUP=DIR`` checks
the update-2 truth HPD of the cases that did not fire against run files of the default filter
(study format, ``DIR/<name>.json``): where the check keeps the mixture the run is the one without
it, so they must be equal.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import time

from hpgm_ros.fileio import open_append, read_text_capped

SKY_EPOCHS = ("2027-01-21T22:00:00Z", "2027-02-19T23:00:00Z", "2027-03-21T01:00:00Z")
PARTICLES = 2000
METRIC_SAMPLES = 2000


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return out


def _cases(groups: list[str], seeds: list[int], sky_seeds: list[int]):
    for g in groups:
        if g == "sky":
            for epoch in SKY_EPOCHS:
                for angles in ("azel", "radec"):
                    name = f"sky_{angles}_{epoch[:10].replace('-', '')}"
                    for s in sky_seeds:
                        yield name, s, dict(epoch_utc=epoch, frames="iers", dynamics="ephemeris", angles=angles)
        else:
            for s in seeds:
                yield g, s, {}


def run(args) -> int:
    from hpgm_ros.threads import limit_threads

    limit_threads(1, 1)
    from hpgm_ros.analysis.experiment import run_experiment

    done = set()
    if os.path.exists(args.out):
        done = {(d["group"], d["seed"]) for d in map(json.loads, read_text_capped(args.out).splitlines())}
    over = {"pgm2": {"sheet_check_mass": args.mass}}
    only = {(c.rpartition(":")[0], int(c.rpartition(":")[2])) for c in args.cases.split(",")} if args.cases else None
    for group, seed, opts in _cases(args.groups.split(","), _seeds(args.seeds), _seeds(args.sky_seeds)):
        if (group, seed) in done or (only is not None and (group, seed) not in only):
            continue
        scenario = "nrho" if group.startswith("sky") else group
        t0 = time.process_time()
        res = run_experiment(scenario, method="hpgm-refine", particles=PARTICLES, seed=seed, max_observations=2,
                             metric_samples=METRIC_SAMPLES, config_overrides=over, **opts)
        cpu = time.process_time() - t0
        st = res["steps"][1] if len(res["steps"]) > 1 else {}
        rec = dict(group=group, seed=seed, scenario=scenario, mass=args.mass, cpu_s=round(cpu, 2),
                   n_steps=len(res["steps"]), stage=st.get("stage"), t_s=st.get("t_s"),
                   sheet_mass_above=st.get("sheet_mass_above"), sheet_replaced=st.get("sheet_replaced"),
                   sheet_skipped=st.get("sheet_skipped"), truth_hpd=st.get("truth_hpd"), nees=st.get("nees"),
                   runtime_s=st.get("runtime_s"), error=res.get("error"), **opts)
        with os.fdopen(open_append(args.out), "a") as fh:   # never through a link, never blocking on a FIFO
            fh.write(json.dumps(rec) + "\n")
        print(f"{group} seed {seed}: share {rec['sheet_mass_above']}, replaced {rec['sheet_replaced']}, "
              f"HPD {rec['truth_hpd']}, {cpu:.1f} s CPU", flush=True)
    return 0


def _run_file(directory: str, scenario: str, seed: int) -> str | None:
    hits = glob.glob(os.path.join(directory, f"{scenario}__hpgm-refine__N{PARTICLES}__s{seed}.json")) + glob.glob(
        os.path.join(directory, f"{scenario}__hpgm-refine__N{PARTICLES}__s{seed}__*.json"))
    return hits[0] if hits else None


def table(args) -> int:
    recs = [json.loads(line) for line in read_text_capped(args.out).splitlines()]
    compare = dict(c.split("=", 1) for c in args.compare)
    groups: dict[str, list[dict]] = {}
    for r in recs:
        groups.setdefault(r["group"], []).append(r)
    print("| group | seeds | checked | fired | share > threshold but refused by the guards | largest share kept "
          "(seed) | CPU per case: median, max (s) | update-2 HPD equal to the run file where kept |")
    print("|---|---|---|---|---|---|---|---|")
    fired = []
    for g, rs in groups.items():
        rs.sort(key=lambda r: r["seed"])
        mass = rs[0]["mass"]
        checked = [r for r in rs if r["sheet_replaced"] is not None]
        fire = [r for r in rs if r["sheet_replaced"]]
        refused = [r for r in checked if not r["sheet_replaced"] and (r["sheet_mass_above"] or 0.0) > mass]
        kept = [r for r in checked if not r["sheet_replaced"] and r["sheet_mass_above"] is not None
                and r["sheet_mass_above"] <= mass]
        top = max(kept, key=lambda r: r["sheet_mass_above"], default=None)
        cpu = sorted(r["cpu_s"] for r in rs)
        same = "-"
        if g in compare:
            n_eq = n_cmp = 0
            for r in rs:
                f = None if r["sheet_replaced"] else _run_file(compare[g], r["scenario"], r["seed"])
                if f is None:
                    continue
                ref = json.loads(read_text_capped(f))["steps"][1]
                n_cmp += 1
                n_eq += ref["truth_hpd"] == r["truth_hpd"] and ref["nees"] == r["nees"]
            same = f"{n_eq} of {n_cmp}"
        ref_txt = ", ".join(f"{r['seed']} ({r['sheet_mass_above']:.4f})" for r in refused) or "none"
        print(f"| {g} | {rs[0]['seed']}-{rs[-1]['seed']} | {len(checked)} of {len(rs)} | {len(fire)} | {ref_txt} | "
              + (f"{top['sheet_mass_above']:.4f} ({top['seed']})" if top else "-")
              + f" | {cpu[len(cpu) // 2]:.1f}, {cpu[-1]:.1f} | {same} |")
        fired += fire
    for r in fired:
        print(f"fired: {r['group']} seed {r['seed']}: share {r['sheet_mass_above']:.4f}, update-2 HPD "
              f"{r['truth_hpd']:.4f}, NEES {r['nees']:.2f}")
    skipped = [r for r in recs if r.get("sheet_skipped")]
    for r in skipped:
        print(f"skipped: {r['group']} seed {r['seed']}: {r['sheet_skipped']}")
    print(f"{len(recs)} cases, {sum(r['cpu_s'] for r in recs):.0f} s CPU in all")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out")
    r.add_argument("--groups", default="nrho,butterfly,sky")
    r.add_argument("--seeds", default="1-40")
    r.add_argument("--sky-seeds", default="1-10")
    r.add_argument("--mass", type=float, default=0.005, help="pgm2.sheet_check_mass")
    r.add_argument("--cases", default="", help="only these GROUP:SEED cases (comma-separated) of the groups")
    t = sub.add_parser("table")
    t.add_argument("out")
    t.add_argument("--compare", action="append", default=[], help="GROUP=RUNS_DIR")
    a = ap.parse_args()
    return run(a) if a.cmd == "run" else table(a)


if __name__ == "__main__":
    raise SystemExit(main())
