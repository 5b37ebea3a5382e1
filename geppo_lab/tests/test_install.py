"""The install and the layout: the wheel holds every module and requirements.txt,
the imports run one way, and a venv made from requirements-lock.txt reproduces a
shipped run row for row."""
import ast
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import geppo_lab
from geppo_lab import rundir

from geppo_lab.tests.helpers import HERE, read_log


LOCK_FILE = os.path.join(HERE, "requirements-lock.txt")


REPRO_UPDATES = 4                              # the rows compared: a few updates, seconds of training


CHEAP_ENVS = ("Hopper-v4", "HalfCheetah-v4")   # the cheapest simulators of the shipped runs


THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def locked_versions(path=LOCK_FILE):
    """{name: version} of the lock file's `name==version` lines."""
    pins = {}
    for line in open(path):
        line = line.split("#")[0].strip()
        if line:
            name, sep, ver = line.partition("==")
            assert sep and ver, f"{path}: {line!r} is not name==version"
            pins[name.strip()] = ver.strip()
    return pins


def installed_version(name):
    from importlib.metadata import version, PackageNotFoundError
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def shipped_runs_with_a_kernel(root=HERE):
    """(run directory, config, its first REPRO_UPDATES rows) of every shipped run under
    results/runs* whose config.json records the BLAS kernels it ran on (runs since
    6e3feef do), made by committed code, and not resumed within those rows (a resume
    may have run under other packages)."""
    for path in sorted(Path(root, "results").glob("runs*/*/config.json")):
        cfg = json.load(open(path))
        if not cfg.get("blas") or (cfg.get("code") or {}).get("modified") != []:
            continue
        rows = read_log(str(path.parent), drop_time=False)[:REPRO_UPDATES]
        if len(rows) == REPRO_UPDATES and all(r["steps"] >= int(rows[-1]["steps"]) for r in cfg.get("resumes", [])):
            yield path.parent, cfg, rows


def without_flag(argv, flag):
    """argv less `flag VALUE` and `flag=VALUE`."""
    out, skip = [], False
    for word in argv:
        if skip:
            skip = False
        elif word == flag:
            skip = True
        elif not word.startswith(flag + "="):
            out.append(word)
    return out


def test_without_flag_drops_both_spellings():
    assert without_flag(["--env", "Hopper-v4", "--out", "a", "--seed", "5", "--out=b"], "--out") == [
        "--env", "Hopper-v4", "--seed", "5"]


def test_a_shipped_run_is_reproduced_row_for_row(tmp_path):
    """Under the packages of requirements-lock.txt and the OpenBLAS kernel a shipped run
    records, its command (with another --out, and --total-steps for REPRO_UPDATES
    updates) gives its first rows of progress.csv again, every column but the timings:
    a seed is a run, and the current code still makes the shipped logs. Elsewhere the
    test is skipped, saying what differs: other versions or another kernel give another
    trajectory from the same seed (another sample of the same algorithm)."""
    differ = [f"{name} {installed_version(name) or 'not'} installed, {ver} locked"
              for name, ver in locked_versions().items() if installed_version(name) != ver]
    if differ:
        pytest.skip("the installed packages are not requirements-lock.txt's (pip install -r requirements-lock.txt "
                    "to run this test): " + "; ".join(differ))
    candidates = list(shipped_runs_with_a_kernel())
    if not candidates:
        pytest.skip("no shipped run under results/runs* records its BLAS kernel yet (config.json's 'blas')")
    versions, kernels = rundir.package_versions(), rundir.blas_kernels()

    def differences(cfg):
        return ([f"{name}: {versions.get(name)} here, {ver} in the run" for name, ver in cfg["versions"].items()
                 if versions.get(name) != ver] +
                [f"{lib}'s OpenBLAS kernel: {kernels.get(lib)} here, {kernel} in the run"
                 for lib, kernel in cfg["blas"].items() if kernels.get(lib) != kernel])

    cost = lambda c: (c[1]["env"] not in CHEAP_ENVS, float(c[2][-1]["time"]))    # its own seconds for those rows
    matching = [c for c in candidates if not differences(c[1])]
    if not matching:
        d, cfg, _ = min(candidates, key=cost)
        pytest.skip(f"no shipped run was made under this machine's versions and BLAS kernels: {d.parent.name}/{d.name} "
                    f"differs in {'; '.join(differences(cfg))}" +
                    (f" (and {len(candidates) - 1} other runs that record a kernel differ too)"
                     if len(candidates) > 1 else ""))
    d, cfg, shipped = min(matching, key=cost)
    argv = shlex.split(cfg["command"])                       # python geppo.py --env ... --out ...
    argv = argv[next(i for i, w in enumerate(argv) if os.path.basename(w) == "geppo.py") + 1:]
    out = tmp_path / "again"
    cmd = [sys.executable, "geppo.py", *without_flag(without_flag(argv, "--out"), "--total-steps"),
           "--out", str(out), "--total-steps", shipped[-1]["steps"]]
    proc = subprocess.run(cmd, cwd=HERE, capture_output=True, text=True, timeout=900,
                          env={**os.environ, **dict.fromkeys(THREADS, "1")})     # one thread, as sweep.py runs them
    assert proc.returncode == 0, f"{shlex.join(cmd)} failed:\n{proc.stderr[-3000:]}"
    made = json.load(open(out / "config.json"))
    assert (made["versions"], made["blas"]) == (cfg["versions"], cfg["blas"]), "the run's process saw other ones"
    again = read_log(str(out))
    shipped = [{rundir.RENAMED_COLUMNS.get(k, k): v for k, v in r.items() if k not in rundir.TIME_COLUMNS}
               for r in shipped]                      # under today's column names
    settings = lambda c: {k: v for k, v in c.items() if k not in rundir.NOT_SETTINGS and k != "total_steps"}
    changed = sorted(k for k in settings(cfg).keys() | settings(made).keys() if cfg.get(k) != made.get(k))
    where = f"{d.parent.name}/{d.name} (made at {cfg['code']['commit'][:7]})" + (
        f"; settings now other than the run's: {changed}" if changed else "")
    assert [list(r) for r in again] == [list(r) for r in shipped], f"{where}: other columns"
    for i, (a, s) in enumerate(zip(again, shipped)):
        diff = {k: (s[k], a[k]) for k in s if a[k] != s[k]}
        assert not diff, f"{where}: row {i + 1} (steps {s['steps']}) differs, {{column: (shipped, now)}}: {diff}"
    assert len(again) == len(shipped) == REPRO_UPDATES


CORE = ("geppo", "nets", "vtrace", "weights")     # the algorithm, at the root; the rest is the package geppo_lab


def build_wheel(tmp_path):
    """pip wheel of a copy of the repository (setuptools, no network): the wheel's path."""
    from importlib.util import find_spec
    if find_spec("setuptools") is None:
        pytest.skip("setuptools is not installed: pip install 'setuptools>=70.1' to build the wheel without a network")
    if find_spec("setuptools.command.bdist_wheel") is None and find_spec("wheel") is None:
        pytest.skip("this setuptools makes no wheel without the wheel package: pip install 'setuptools>=70.1' "
                    "(or wheel) to build it without a network")
    src = tmp_path / "src"                      # a copy: a build leaves build/ and *.egg-info/ beside the sources
    shutil.copytree(HERE, src, ignore=shutil.ignore_patterns(".*", "results", "docs", "runs", "build", "*.egg-info",
                                                             "__pycache__"))
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                           "-w", str(tmp_path / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    return wheel


def test_the_wheel_holds_four_modules_and_one_package_and_requirements_txt(tmp_path):
    """The wheel holds the algorithm's four modules and the package geppo_lab (each of its
    modules, none of its tests) and nothing else besides its metadata, so that installed
    it adds four top-level names and one package; it requires what requirements.txt does,
    with the same lower bounds."""
    import zipfile
    wheel = build_wheel(tmp_path)
    names = {n for n in zipfile.ZipFile(wheel).namelist() if ".dist-info/" not in n}
    package = {f"geppo_lab/{f}" for f in os.listdir(os.path.join(HERE, "geppo_lab")) if f.endswith(".py")}
    assert {"geppo_lab/cli.py", "geppo_lab/__init__.py", "geppo_lab/sweep.py"} <= package
    assert names == {f"{m}.py" for m in CORE} | package
    (top,) = [n for n in zipfile.ZipFile(wheel).namelist() if n.endswith(".dist-info/top_level.txt")] or [None]
    if top:
        assert sorted(zipfile.ZipFile(wheel).read(top).decode().split()) == sorted([*CORE, "geppo_lab"])
    (meta,) = [n for n in zipfile.ZipFile(wheel).namelist() if n.endswith(".dist-info/METADATA")]
    requires = [line.split(":", 1)[1].replace(" ", "") for line in zipfile.ZipFile(wheel).read(meta).decode().splitlines()
                if line.startswith("Requires-Dist:")]
    wanted = [line.split("#")[0].strip().replace(" ", "") for line in open(os.path.join(HERE, "requirements.txt"))]
    assert sorted(r for r in requires if "extra==" not in r) == sorted(w for w in wanted if w)
    assert 'matplotlib;extra=="plot"' in requires


def test_installed_the_commands_and_the_python_names_work_from_another_directory(tmp_path):
    """The wheel installed into a directory of its own (no clone on the path): from another
    directory, the geppo command (pyproject.toml's script, geppo_lab.cli:run) trains and
    prints its commands as `geppo ...`, `python -m geppo_lab.sweep --dry-run` lists its runs,
    geppo_lab.load_policy loads the agent, and a user's own stats.py or cli.py beside
    their script shadows nothing of ours."""
    wheel = build_wheel(tmp_path)
    site = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--target", str(site),
                           str(wheel)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    work = tmp_path / "work"
    work.mkdir()
    for own in ("stats", "cli", "envs", "plot"):          # a user's own modules of the same names
        (work / f"{own}.py").write_text("raise ImportError('the user\'s own module was imported')\n")
    (tmp_path / "bin").mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "PATH": f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}"}
    script = tmp_path / "bin" / "geppo"                   # what pip writes for the console script
    script.write_text(f"#!{sys.executable}\nimport sys\nfrom geppo_lab.cli import run\nsys.exit(run())\n")
    script.chmod(0o755)
    proc = subprocess.run(["geppo", "--env", "Pendulum-v1", "--n", "256", "--minibatches", "4", "--epochs", "1",
                           "--total-steps", "512", "--out", "run"], cwd=work, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "  evaluate it    geppo --evaluate run --episodes 10\n" in proc.stdout
    cfg = json.load(open(work / "run" / "config.json"))
    assert cfg["command"].startswith("python ") and cfg["command"].endswith(
        "geppo.py --env Pendulum-v1 --n 256 --minibatches 4 --epochs 1 --total-steps 512 --out run")
    code = "import numpy as np, geppo_lab; print(geppo_lab.load_policy('run')(np.zeros(3)).shape)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "(1,)", proc.stderr
    proc = subprocess.run([sys.executable, "-m", "geppo_lab.sweep", "--envs", "Pendulum-v1", "--seeds", "0-1",
                           "--dry-run"], cwd=work, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.startswith("6 runs"), proc.stdout + proc.stderr


def local_imports(path, top_level_only=False):
    """The repository's modules that the file at path imports, as names: a core module's
    ("geppo"), a package module's ("geppo_lab.runs"; `from geppo_lab import runs` too, and
    the package itself "geppo_lab"); anywhere in it (a function's import too), or with
    top_level_only those that load with it."""
    tree = ast.parse(open(path).read())
    pkg = {"geppo_lab." + f[:-3] for f in os.listdir(os.path.join(HERE, "geppo_lab")) if f.endswith(".py")}
    local = set(CORE) | pkg | {"geppo_lab"}
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            subs = {f"{node.module}.{a.name}" for a in node.names} & pkg
            found |= subs or {node.module}
    return {m.removesuffix(".__init__") for m in found} & local


def test_imports_run_one_way_and_the_algorithm_imports_only_its_own():
    """No module imports one that imports it, at any depth and by any import (one inside a
    function too), the package's modules included; the core imports nothing of the
    package; geppo.py loads only the networks and V-trace."""
    files = {m: os.path.join(HERE, m + ".py") for m in CORE}
    files.update({"geppo_lab." + f[:-3]: os.path.join(HERE, "geppo_lab", f)
                  for f in os.listdir(os.path.join(HERE, "geppo_lab")) if f.endswith(".py")})
    files["geppo_lab"] = files.pop("geppo_lab.__init__")
    graph = {m: local_imports(path) - {m} for m, path in files.items()}
    assert len(graph) >= 14 and "geppo_lab.sweep" in graph

    def reach(m, seen):
        for d in graph.get(m, ()):
            if d not in seen:
                seen.add(d)
                reach(d, seen)
        return seen
    circles = sorted(m for m in graph if m in reach(m, set()))
    assert circles == [], f"modules on an import circle: {circles} ({ {m: sorted(graph[m]) for m in circles} })"
    assert local_imports(files["geppo"], top_level_only=True) == {"nets", "vtrace"}
    assert graph["geppo"] == {"nets", "vtrace"}            # the script's hand-over to the package is no import
    for low in ("nets", "vtrace", "weights"):
        assert graph[low] == set(), f"{low}.py is at the bottom and imports {graph[low]}"
    assert not any("geppo" in graph[m] for m in ("geppo_lab.envs", "geppo_lab.runs", "geppo_lab.agent"))
    assert "geppo" in graph["geppo_lab.cli"] and "geppo_lab.runs" in graph["geppo_lab.cli"]     # the graph sees both kinds
    assert graph["geppo_lab"] == {"geppo", "geppo_lab.cli", "geppo_lab.agent"}     # train and load_policy


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="counts threads in /proc")
def test_the_program_keeps_blas_to_one_thread_however_it_is_started():
    """geppo.py sets BLAS to one thread before numpy loads it; the package (the `geppo`
    command, geppo_lab.train, python -m geppo_lab.sweep) must import it first, or numpy
    starts one BLAS thread per core. The threads of the process after `import
    geppo_lab.cli` with the variables unset, against set."""
    code = "import geppo_lab.cli; print([x for x in open('/proc/self/status') if x.startswith('Threads')][0].split()[1])"
    unset = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                              "MKL_NUM_THREADS")}
    threads = [subprocess.run([sys.executable, "-c", code], cwd=HERE, env=env, capture_output=True, text=True,
                              check=True).stdout.strip() for env in (unset, {**unset, "OPENBLAS_NUM_THREADS": "1"})]
    assert threads[0] == threads[1]
