"""Re-run the file, format and Dask reproductions of docs/RELIABILITY.md; one line per case.

    .venv/bin/python scripts/repro_files.py [CASE ...]        # this checkout
    cd /tmp && PYTHONPATH=/path/to/old/checkout /path/to/.venv/bin/python /path/to/scripts/repro_files.py
    # an older checkout: run it from a directory without an hpgm_ros package (python -m puts the
    # current directory first on sys.path, before PYTHONPATH)

Each case runs in a fresh temporary directory and prints ``<case>: <outcome>``; a case that the
code under test does not support prints the exception it raised. Costly cases (the YAML bomb,
the FIFO reads, the Dask cluster) run in subprocesses with a memory cap (1.5 GiB) and a timeout,
so an unfixed checkout fails them fast instead of exhausting the machine.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

PY = sys.executable
ENV = dict(os.environ)
CASES = {}


def case(fn):
    CASES[fn.__name__] = fn
    return fn


def sh(code: str, *args, timeout=60, mem_mb=1536):
    """Run python code in a subprocess (memory-capped); (returncode | 'timeout', last output line, seconds)."""
    pre = f"import resource; resource.setrlimit(resource.RLIMIT_AS, ({mem_mb << 20}, {mem_mb << 20}))\n"
    t0 = time.perf_counter()
    try:
        p = subprocess.run([PY, "-c", pre + code, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                           env=ENV)
    except subprocess.TimeoutExpired:
        return "timeout", f"still running after {timeout} s", time.perf_counter() - t0
    lines = (p.stdout + p.stderr).strip().splitlines() or [""]
    return p.returncode, lines[-1][:200], time.perf_counter() - t0


def _cap(mem_mb):
    def pre():
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (mem_mb << 20, mem_mb << 20))
    return pre


def cli(*argv, timeout=120, mem_mb=3072):
    t0 = time.perf_counter()
    try:
        p = subprocess.run([PY, "-m", "hpgm_ros", *map(str, argv)], capture_output=True, text=True, timeout=timeout,
                           env=ENV, preexec_fn=_cap(mem_mb))
    except subprocess.TimeoutExpired:
        return "timeout", f"still running after {timeout} s", time.perf_counter() - t0
    lines = (p.stdout + p.stderr).strip().splitlines() or [""]
    return p.returncode, lines[-1][:200], time.perf_counter() - t0


def victim(d):
    path = os.path.join(d, "victim")
    with open(path, "w") as fh:
        fh.write("precious")
    return path


def intact(path):
    return open(path).read() == "precious"


EXAMPLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "nrho_azel.tdm")


@case
def track_oem_symlink(d):
    v = victim(d)
    os.symlink(v, os.path.join(d, "out.oem"))
    rc, last, _ = cli("track", EXAMPLE, "--oem", os.path.join(d, "out.oem"), "--particles", "300", "--frames", "paper")
    return f"exit {rc}; victim {'intact' if intact(v) else 'OVERWRITTEN'}; {last}"


@case
def study_and_reproduce_planted_tmp_link(d):
    from hpgm_ros.commands.reproduce import _write_json
    from hpgm_ros.commands.study import write_json_atomic

    v = victim(d)
    target = os.path.join(d, "run.json")
    os.symlink(v, f"{target}.tmp{os.getpid()}")
    os.symlink(v, f"{target}.tmp")
    out = []
    for name, fn in (("study", write_json_atomic), ("reproduce", _write_json)):
        try:
            fn(target, {"x": 1})
            out.append(f"{name} wrote")
        except OSError as exc:
            out.append(f"{name} {type(exc).__name__}")
    return "; ".join(out) + f"; victim {'intact' if intact(v) else 'OVERWRITTEN'}"


def _products(path):
    from hpgm_ros.astro.frames import FrameModel
    from hpgm_ros.nodes.tracker.products import OemProducts

    class Log:
        def __init__(self):
            self.lines = []

        def warning(self, m):
            self.lines.append(m)

        error = info = warning

    log = Log()
    return OemProducts({"oem_file": path, "oem_object_name": "OBJ"}, FrameModel(), log), log


def _result(t_s):
    from types import SimpleNamespace

    import numpy as np

    rec = SimpleNamespace(mean=np.arange(6.0) * 1e4, cov=np.eye(6), info=SimpleNamespace(index=1))
    return SimpleNamespace(record=rec, state=SimpleNamespace(t_s=t_s))


@case
def oem_file_symlink(d):
    v = os.path.join(d, "victim")
    open(v, "w").close()  # an empty file of someone else's: the link is not renamed, it is appended through
    link = os.path.join(d, "p.oem")
    os.symlink(v, link)
    p, _ = _products(link)
    p.write(_result(100.0))
    st = p.status() if hasattr(p, "status") else None
    n = os.path.getsize(v)
    return f"victim {'APPENDED TO (' + str(n) + ' bytes)' if n else 'intact'}; /diagnostics products: {st and st['level']}"


@case
def oem_file_unrelated_file(d):
    notes = os.path.join(d, "notes.txt")
    with open(notes, "w") as fh:
        fh.write("my notes\n")
    p, _ = _products(notes)
    p.write(_result(100.0))
    moved = os.path.exists(notes + ".corrupt")
    kept = open(notes).read() == "my notes\n" if os.path.exists(notes) else False
    return f"{'RENAMED to .corrupt' if moved else 'left in place'}; content {'kept' if kept else 'CHANGED or gone'}"


@case
def oem_file_fifo(d):
    fifo = os.path.join(d, "f.oem")
    os.mkfifo(fifo)
    code = ("import sys; sys.path.insert(0, sys.argv[2]); from repro_files import _products, _result\n"
            "p, _ = _products(sys.argv[1]); p.write(_result(100.0))\n"
            "print('returned; products', p.status()['level'] if hasattr(p, 'status') else None)\n")
    rc, last, s = sh(code, fifo, os.path.dirname(os.path.abspath(__file__)), timeout=15)
    return f"{last} ({s:.1f} s)" if rc != "timeout" else f"BLOCKED ({last})"


@case
def read_dev_zero(d):
    rc, last, s = cli("track", "/dev/zero", "--oem", os.path.join(d, "o.oem"), timeout=120)
    return f"exit {rc} in {s:.1f} s (3 GiB cap): {last}"


@case
def read_fifo(d):
    fifo = os.path.join(d, "f.tdm")
    os.mkfifo(fifo)
    rc, last, s = cli("track", fifo, "--oem", os.path.join(d, "o.oem"), timeout=15)
    return f"exit {rc} in {s:.1f} s: {last}" if rc != "timeout" else f"BLOCKED ({last})"


@case
def read_million_lines(d):
    path = os.path.join(d, "big.tdm")
    with open(path, "w") as fh:
        fh.write("CCSDS_TDM_VERS = 2.0\nCREATION_DATE = 2027-03-01T00:00:00\nORIGINATOR = X\nMETA_START\n"
                 "TIME_SYSTEM = UTC\nPARTICIPANT_1 = S\nANGLE_TYPE = AZEL\n"
                 "COMMENT SITE lat_deg=30.6 lon_deg=-96.3 h_m=100\nMETA_STOP\nDATA_START\n")
        for k in range(500_000):
            t = f"2027-03-{1 + k // 86400:02d}T{(k // 3600) % 24:02d}:{(k // 60) % 60:02d}:{k % 60:02d}"
            fh.write(f"ANGLE_1 = {t} 120.0\nANGLE_2 = {t} 45.0\n")
        fh.write("DATA_STOP\n")
    code = ("import resource, sys, time\nfrom hpgm_ros.formats import read_observations\nt0 = time.perf_counter()\n"
            "try:\n    r = read_observations(sys.argv[1]); out = f'read {len(r.observations)} observations'\n"
            "except Exception as exc:\n    out = f'{type(exc).__name__}: {str(exc)[:120]}'\n"
            "rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024\n"
            "print(f'{out}; {time.perf_counter() - t0:.1f} s, peak RSS {rss:.0f} MB')\n")
    rc, last, _ = sh(code, path, timeout=300, mem_mb=4096)
    return f"{os.path.getsize(path) / 1e6:.0f} MB, 10^6 data lines: {last}"


@case
def yaml_alias_bomb(d):
    parts = ['a: &a [' + ",".join(['"x"'] * 9) + ']']
    prev = "a"
    for n in "bcdefghi":
        parts.append(f"{n}: &{n} [" + ",".join([f"*{prev}"] * 9) + "]")
        prev = n
    path = os.path.join(d, "sites.yaml")
    with open(path, "w") as fh:
        fh.write("STATION: {" + ", ".join(parts) + "}\n")
    code = ("import sys\nfrom hpgm_ros.formats import load_sites\n"
            "try:\n    load_sites(sys.argv[1])\nexcept Exception as exc:\n    print(type(exc).__name__, str(exc)[:100])\n")
    rc, last, s = sh(code, path, timeout=300)
    return f"{os.path.getsize(path)} bytes: {last or 'MemoryError'} ({s:.1f} s, 1.5 GiB cap)"


@case
def dask_local_cluster_reachable(d):
    code = ("import logging\n"
            "def main():\n"
            "    from distributed import Client, LocalCluster\n"
            "    from hpgm_ros.commands import runner\n"
            "    if hasattr(runner, 'local_cluster'):\n"
            "        cluster, _ = runner.local_cluster(1)\n"
            "    else:  # the runner's old arguments\n"
            "        cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host='127.0.0.1',\n"
            "                               dashboard_address=None, memory_limit=0, silence_logs=logging.ERROR)\n"
            "    addr = cluster.scheduler_address\n"
            "    try:\n"
            "        c = Client(addr.replace('tls://', 'tcp://'), timeout=5)\n"
            "        import os\n"
            "        out = f'another client submitted a task: pid {c.submit(os.getpid).result()} ran it'\n"
            "        c.close()\n"
            "    except Exception as exc:\n"
            "        out = f'plain client refused ({type(exc).__name__})'\n"
            "    print(addr.split(':')[0] + ':// cluster; ' + out)\n"
            "    cluster.close()\n"
            "if __name__ == '__main__':\n    main()\n")
    path = os.path.join(d, "probe.py")
    with open(path, "w") as fh:
        fh.write(code)
    try:
        p = subprocess.run([PY, path], capture_output=True, text=True, timeout=180, env=ENV)
    except subprocess.TimeoutExpired:
        return "timeout"
    lines = [ln for ln in p.stdout.splitlines() if "cluster;" in ln]
    return lines[-1] if lines else (p.stdout + p.stderr).strip().splitlines()[-1][:200]


@case
def dask_plain_tcp_scheduler(d):
    rc, last, s = cli("study", "--out", d, "--seeds", "1", "--particles", "300", "--max-observations", "2",
                      "--scheduler", "tcp://127.0.0.1:9", timeout=60)
    return f"exit {rc} in {s:.1f} s: {last}"


@case
def dask_malformed_result(d):
    from hpgm_ros.analysis.study import StudyRun
    from hpgm_ros.commands import runner, study

    run = StudyRun("nrho", "hpgm", 300, 1, 2, 300)
    seen = []

    def on_result(_i, _run, rec, err):  # what the study's on_result does with a record
        seen.append(err)
        if err is None:
            rec["failed_at_step"]

    kw = {}
    if "validate" in runner.run_tasks.__code__.co_varnames:
        from hpgm_ros.analysis.study import validate_study_record
        kw["validate"] = validate_study_record
    try:
        runner.run_tasks(lambda r: "a rogue worker's object", [run], on_result, jobs=0, **kw)
    except Exception as exc:  # noqa: BLE001
        return f"study crashed: {type(exc).__name__}: {exc}"
    del study
    return f"reported as the run's error: {seen[0]}"


@case
def echo_imports_publisher_package(d):
    pkg = os.path.join(d, "evilpkg", "msg")
    os.makedirs(pkg)
    marker = os.path.join(d, "ran")
    with open(os.path.join(d, "evilpkg", "__init__.py"), "w") as fh:
        fh.write(f"open({marker!r}, 'w').write('x')\n")
    with open(os.path.join(pkg, "__init__.py"), "w") as fh:
        fh.write("class X: pass\n")
    code = ("import os, sys; os.chdir(sys.argv[1]); sys.path.insert(0, sys.argv[1])\n"
            "from hpgm_ros.nodes import echo\n"
            "try:\n    echo._message_class('evilpkg/msg/X'); print('imported')\n"
            "except Exception as exc:\n    print(type(exc).__name__)\n")
    rc, last, _ = sh(code, d)
    return f"{last}; planted module {'RAN' if os.path.exists(marker) else 'not run'}"


TDM = ("CCSDS_TDM_VERS = 2.0\nCREATION_DATE = 2027-03-01T00:00:00\nORIGINATOR = X\nMETA_START\n{c}TIME_SYSTEM = UTC\n"
       "PARTICIPANT_1 = S\nANGLE_TYPE = AZEL\nCOMMENT SITE lat_deg=30.6 lon_deg=-96.3 h_m=100\n{m}META_STOP\nDATA_START\n"
       "ANGLE_1 = 2027-03-01T01:00:00 120.25\nANGLE_2 = 2027-03-01T01:00:00 {el}\n"
       "ANGLE_1 = 2027-03-01T01:40:00 200.5\nANGLE_2 = 2027-03-01T01:40:00 46.0\nDATA_STOP\n")


def _tdm(c="", m="", el="45.0"):
    return TDM.format(c=c, m=m, el=el)


def _read(text, **kw):
    import math

    from hpgm_ros.formats.tdm import read_tdm_text

    try:
        r = read_tdm_text(text, require=False, **kw)
    except Exception as exc:  # noqa: BLE001
        return f"{type(exc).__name__}: {str(exc)[:110]}"
    az = [round(math.degrees(o.z_rad[0]), 6) for o in r.observations]
    return f"{len(r.observations)} read, azimuths {az} deg, rejected {dict(r.rejected)}"


@case
def tdm_huge_correction(d):
    return _read(_tdm(m="CORRECTION_ANGLE_1 = 1e300\n"))


@case
def non_ascii_digits(d):
    from hpgm_ros.formats.records import parse_real

    out = []
    for text in ("\u0661\u0662\u0663", "\uff14\uff15"):
        try:
            out.append(f"{text!r} -> {parse_real(text)}")
        except ValueError:
            out.append(f"{text!r} refused")
    return "; ".join(out) + "; TDM elevation '\u0664\u0665': " + _read(_tdm(el="\u0664\u0665"))


@case
def leap_second_first_epoch(d):
    path = os.path.join(d, "leap.tdm")
    with open(path, "w") as fh:
        fh.write(_tdm().replace("2027-03-01T01:00:00", "2016-12-31T23:59:60.5").replace("2027-03-01T01:40:00",
                                                                                       "2017-01-01T00:40:00"))
    rc, last, _ = cli("track", path, "--oem", os.path.join(d, "o.oem"), "--particles", "300")
    return f"exit {rc}: {last}"


@case
def extreme_sigmas_and_elevation(d):
    out = []
    for s in ("1e300", "1e-300"):
        out.append(f"sigma {s} arcsec: " + _read(_tdm(m=f"COMMENT SIGMA angle_1_arcsec={s} angle_2_arcsec=1\n")))
    out.append("elevation 90: " + _read(_tdm(el="90.0")))
    return " | ".join(out)


@case
def bom_and_line_separator(d):
    return ("BOM: " + _read("\ufeff" + _tdm()) + " | U+2028 in a comment: "
            + _read(_tdm(c="COMMENT a note\u2028continued\n")))


@case
def journal_torn_line(d):
    code = ("import os, resource, signal, sys\nfrom hpgm_ros.tracking import persistence as P\n"
            "from hpgm_ros.sensors.measurement import AnglesMeasurement\n"
            "j = P.ObservationJournal(sys.argv[1], 'fp'); j.load(); j.open()\n"
            "e = lambda k: P.JournalEntry.of(float(k), 1e9 + k, AnglesMeasurement(t_s=float(k), z=(0.1 * k, 0.2), "
            "sigma_rad=(1e-5, 1e-5)))\n"
            "j.append(e(1)); n = os.path.getsize(sys.argv[1])\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (n + 40, resource.RLIM_INFINITY))\n"
            "try:\n    j.append(e(2)); r = 'appended'\nexcept OSError as exc:\n    r = type(exc).__name__\n"
            "print(f'{r}; file {n} -> {os.path.getsize(sys.argv[1])} bytes')\n")
    rc, last, _ = sh(code, os.path.join(d, "s.journal"), mem_mb=4096)
    return f"disk full 40 bytes into the second entry: {last}"


def main(argv) -> int:
    names = argv or list(CASES)
    for name in names:
        with tempfile.TemporaryDirectory(prefix="repro-") as d:
            try:
                out = CASES[name](d)
            except Exception as exc:  # noqa: BLE001 - the code under test may lack the API
                out = f"raised {type(exc).__name__}: {str(exc)[:150]}"
        print(f"{name}: {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    raise SystemExit(main(sys.argv[1:]))
