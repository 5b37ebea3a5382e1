"""README.md and docs/*.md: the paper map names existing code and tests, every
path and anchor they name is tracked, and every results block is what plot.py
makes of the shipped logs."""
import ast
import glob
import os
import re
import shlex
import subprocess

import pytest

from geppo_lab import agent
from geppo_lab import envs
from geppo_lab import cli
import geppo
import nets
from geppo_lab import plot
from geppo_lab import runs
from geppo_lab import tables
import vtrace
import weights

from geppo_lab.tests.helpers import HERE, make_fake_sweep


OUTPUT_DIRS = ("runs", ".venv", ".venv-lock")     # made by the README's commands, ignored by git: never repository paths


def doc_files():
    """README.md and every Markdown page under docs/, as paths relative to the repository."""
    docs = os.path.join(HERE, "docs")
    return ["README.md"] + sorted(f"docs/{f}" for f in os.listdir(docs) if f.endswith(".md"))


def read_doc(name):
    return open(os.path.join(HERE, name)).read()


def test_readme_paper_map_names_existing_code_and_tests():
    text = read_doc("README.md")
    table = re.split(r"\n#{1,3} ", text.split("## The paper map")[1])[0]      # up to the next heading
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| paper")]
    modules = {"geppo": geppo, "nets": nets, "vtrace": vtrace, "weights": weights, "cli": cli, "agent": agent,
               "runs": runs, "envs": envs, "tables": tables, "plot": plot}
    tests = {node.name for f in glob.glob(os.path.join(HERE, "test_*.py")) + glob.glob(os.path.join(HERE, "geppo_lab", "tests", "test_*.py"))
             for node in ast.parse(open(f).read()).body if isinstance(node, ast.FunctionDef)}
    for row in rows:
        paper, _, code, tests = [cell.strip() for cell in row.strip("|").split("|")]
        for name in re.findall(r"`(\w+)\.(\w+)`", code):
            assert hasattr(modules[name[0]], name[1]), f"{paper}: {name} does not exist"
        for name in re.findall(r"`(test_\w+)`", tests):
            assert name in tests, f"{paper}: {name} is no test of a test_*.py file"
        assert re.findall(r"`(test_\w+)`", tests), f"{paper}: no test named"
    listed = " ".join(row.split("|")[1] for row in rows)
    for needed in ["eq. (23)", "eq. (25)", "eq. (27)", "eq. (31)", "eq. (36)", "eq. (37)", "(38)", "eq. (40)",
                   "eq. (41)", "eq. (42)", "eq. (43)", "Theorem 2", "Theorem 3", "Theorem 4", "Theorem 5", "Lemma 4"]:
        assert needed in listed, f"the paper map does not list {needed}"


LINK = r"!?\[[^\]]*\]\(([^)\s]+)"        # [text](target) and ![alt](target)


def page_links(text, page):
    """(target, path, anchor) of every Markdown link and image on `page` whose target has no
    scheme (http:, https:, mailto:): the path resolved against the page's directory, relative to
    the repository (docs/results.md's ../results/runs is results/runs; a pure anchor, #section,
    is the page itself), and the anchor after the #, '' when there is none."""
    for target in re.findall(LINK, text):
        if not re.match(r"[a-z][a-z0-9+.-]*:", target, re.I):
            path, _, anchor = target.partition("#")
            yield target, os.path.normpath(os.path.join(os.path.dirname(page), path)) if path else page, anchor


def readme_repository_paths(text, where="README.md"):
    """The repository paths the page `where` (README.md or docs/NAME.md) promises, as (path, where)
    pairs, each relative to the repository:
    - the path of every Markdown link and image (see page_links) but pure anchors (#section);
      an anchor after a path (results/results.md#hopper) is cut off;
    - every backticked name in the first column of the code table (README.md's "## The code");
    - every argument of a command that looks like a path: in the ```sh blocks (a # comment cut
      off) and in inline code spans that start with `python `, a word (quotes and [ ] stripped)
      that contains a / or ends in a file extension (weights.py, requirements.txt, results/runs),
      and the module file of every `python -m geppo_lab.X` (geppo_lab/X.py),
      is not an option (-x, --x) and is not under runs/ or .venv/, which the commands themselves
      make (runs/RUN_DIR, runs/sweep: the user's output, ignored by git). Commands run from the
      repository's top directory, so these are relative to it, whatever the page."""
    found = [(path, f"{where}: link ({target})") for target, path, _ in page_links(text, where)
             if not target.startswith("#")]
    if "\n## The code" in text:
        files = text.split("\n## The code")[1].split("\n## ")[0]
        for row in files.splitlines():
            if row.startswith("| `"):
                found += [(name, f"{where}: code table") for name in re.findall(r"`([^`]+)`", row.split("|")[1])]
    commands = [line.split(" #")[0] for block in re.findall(r"```sh\n(.*?)```", text, re.S) for line in block.splitlines()]
    commands += re.findall(r"`(python [^`]+)`", text)
    for command in commands:
        words = command.split()
        found += [(f"geppo_lab/{tool.split('.')[1]}.py", f"{where}: command ({' '.join(words)})")     # python -m geppo_lab.X
                  for flag, tool in zip(words, words[1:]) if flag == "-m" and tool.startswith("geppo_lab.")]
        for before, word in zip(["", *words], words):
            if before == "-m":
                continue                                   # a module, named above by its file
            word = word.strip("'\"[]")
            first = word.split("/")[0]
            if (not word.startswith("-") and re.fullmatch(r"[\w.-]+(/[\w.-]*)*", word)
                    and ("/" in word or re.search(r"\.[A-Za-z]\w*$", word)) and first not in OUTPUT_DIRS):
                found.append((word, f"{where}: command ({' '.join(command.split())})"))
    return found


def heading_anchors(text):
    """The anchors of a Markdown page's headings, as GitHub makes them: lower case, punctuation
    but - and _ dropped, spaces as -, a repeated heading's anchor numbered -1, -2, ...;
    lines inside ``` fences are not headings."""
    anchors, seen, fenced = set(), {}, False
    for line in text.splitlines():
        fenced ^= line.startswith("```")
        m = not fenced and re.match(r"#{1,6} +(.*?)\s*$", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).lower()).replace(" ", "-")
            anchors.add(f"{slug}-{seen[slug]}" if slug in seen else slug)
            seen[slug] = seen.get(slug, 0) + 1
    return anchors


def test_readme_heading_anchors_are_githubs():
    text = "# Results\n## `progress.csv` columns\n```sh\n# not a heading\n```\n## Results\n### Wide policy: final return\n"
    assert heading_anchors(text) == {"results", "progresscsv-columns", "results-1", "wide-policy-final-return"}


def test_readme_names_only_tracked_paths():
    """Every repository path README.md or a page of docs/ links to or names in a command (see
    readme_repository_paths) is tracked by git: a file in `git ls-files`, or a directory holding
    one, so that no link or command can point at nothing in a clone. Every page of docs/ is
    linked from README.md, and every anchor (#section) of a link is a heading of the page it
    points to."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=HERE, capture_output=True, text=True)
    except FileNotFoundError:
        pytest.skip("git is not installed")
    if out.returncode != 0:
        pytest.skip(f"not a git checkout: {out.stderr.strip()}")
    tracked = set(out.stdout.split("\0")) - {""}
    tracked_dirs = {f.rsplit("/", i)[0] for f in tracked for i in range(1, f.count("/") + 1)}   # a/b/c.txt: a/b, a
    pages = doc_files()
    paths = {page: readme_repository_paths(read_doc(page), page) for page in pages}
    found = lambda page: {p for p, _ in paths[page]}
    assert {"geppo_lab/plot.py", "geppo_lab/cli.py", "requirements.txt", "results/figures/HalfCheetah-v4_return.png",
            "weights.py", "docs/results.md"} <= found("README.md"), "readme_repository_paths no longer finds the README's paths"
    assert {"results/results.md", "results/results_wide.md", "results/runs", "results/figures/Hopper-v4_return.png",
            "geppo_lab/plot.py"} <= found("docs/results.md"), "readme_repository_paths no longer finds docs/results.md's paths"
    assert {"docs/results.md", "docs/runs.md", "docs/departures.md", "docs/performance.md"} <= set(pages)
    unlinked = set(pages[1:]) - found("README.md")
    assert not unlinked, f"README.md does not link to {sorted(unlinked)}"
    missing = sorted({f"{p} ({where})" for page in pages for p, where in paths[page]
                      if os.path.normpath(p) not in tracked and os.path.normpath(p) not in tracked_dirs})
    assert not missing, "README.md and docs/ name paths that git does not track:\n" + "\n".join(missing)
    links, broken = set(), []
    for page in pages:
        for target, path, anchor in page_links(read_doc(page), page):
            if anchor:
                links.add((path, anchor))
                if anchor not in heading_anchors(read_doc(path)):
                    broken.append(f"{page}: {target}")
    assert {("README.md", "the-paper-map"), ("docs/results.md", "the-tasks"),
            ("docs/runs.md", "progresscsv-columns")} <= links, "no longer finds the anchors of the links"
    assert not broken, "links whose anchor is no heading of their page:\n" + "\n".join(broken)


def test_readme_results_are_the_shipped_logs():
    """Every results table in README.md and docs/ is what plot.py makes of the shipped logs now
    (python -m geppo_lab.plot --readme README.md, and --readme docs/results.md, refill them): no number
    there is typed by hand. The README opens with the main experiment's ten-seed tables (the
    average return and the headline, whose rows include the average read off the authors'
    smoothed curves), then its five-seed headline and the wide policy's; docs/results.md has
    every table, the README's among them, the main experiment's at ten seeds and at five, the
    five-seed experiments drawn from the ten against the paper's number, and the reset
    protocol's lead against the main experiment's (two roots) with its own five-seed draws."""
    blocks = {page: tables.README_BLOCK.findall(read_doc(page)) for page in doc_files()}
    kinds = lambda page: {(m[1], m[2], m[3]) for m in blocks[page]}          # (roots, --envs, kind)
    envs = " --envs HalfCheetah-v4 Hopper-v4 Walker2d-v4 Swimmer-v4 Ant-v5 Humanoid-v5"
    five, ten = envs + " --seeds 0-4", envs + " --seeds 0-9"        # the main experiment's five and ten seeds
    readme = [(m[1], m[2], m[3]) for m in blocks["README.md"]]
    assert readme == [("results/runs", ten, "average"), ("results/runs", ten, "headline"),
                      ("results/runs", five, "headline"), ("results/runs_wide", envs, "headline")]
    assert "the authors' smoothed curves |" in read_doc("README.md")
    assert set(readme) <= kinds("docs/results.md") and len(blocks["docs/results.md"]) >= 21
    assert {kind for _, _, kind in kinds("docs/results.md")} == {"average", "final", "tv", "trend", "headline",
                                                                  "draws", "reach", "robust", "setting"}
    protocol = [m for m in blocks["docs/results.md"] if "results/runs_protocol" in m[1].split()]
    assert [(m[1], m[3]) for m in protocol] == [("results/runs results/runs_protocol", "setting"),   # the lead in each arm
                                                ("results/runs_protocol", "draws")]
    assert {("results/runs", seeds, kind) for seeds in (five, ten)
            for kind in ("average", "headline", "robust", "final", "reach", "tv")} <= kinds("docs/results.md")
    assert ("results/runs", ten, "draws") in kinds("docs/results.md")
    main = [m for m in blocks["docs/results.md"] if m[1] == "results/runs"]
    assert main[0][2] == ten and main[-1][2] == five          # ten seeds first, the paper's five second
    cwd = os.getcwd()
    os.chdir(HERE)                                 # the blocks name their roots relative to the repository
    try:
        for page in blocks:
            if blocks[page]:
                text = read_doc(page)
                assert tables.readme_blocks(text) == text, \
                    f"{page}'s results differ from the logs: run python -m geppo_lab.plot --readme {page}"
    finally:
        os.chdir(cwd)


def test_shipped_results_md_files_are_what_the_readme_commands_make(tmp_path, monkeypatch, capsys):
    """results/results.md, results/results_ten_seeds.md, results/results_wide.md, the reset
    protocol's results/results_protocol.md and the ablation's results/results_theorem3.md (two
    roots: a variant against GePPO) are, byte for byte, what the `python -m geppo_lab.plot ... --table ... --md FILE` commands of README.md and
    docs/ make of the shipped logs now."""
    commands = [c for page in doc_files()
                for c in re.findall(r"^python -m geppo_lab\.plot ((?:\S+ )+?--table .*--md (\S+))$", read_doc(page), re.M)
                if c[1].startswith("results/")]             # a table of the shipped logs, not of the user's runs/
    assert sorted(md for _, md in commands) == ["results/results.md", "results/results_protocol.md",
                                                "results/results_ten_seeds.md", "results/results_theorem3.md",
                                                "results/results_wide.md"]
    monkeypatch.chdir(HERE)                        # the commands name their roots relative to the repository
    for line, md in commands:
        argv = shlex.split(line)
        argv[argv.index("--md") + 1] = str(tmp_path / "made.md")
        plot.main(argv)
        assert (tmp_path / "made.md").read_text() == open(md).read(), f"{md} differs: run {line}"
    capsys.readouterr()


def test_plot_readme_refills_blocks_and_leaves_the_file_whole_on_an_error(tmp_path, monkeypatch):
    """plot.py --readme refills a block from its runs; a block naming a root that is not
    there stops with the error and leaves the file as it was."""
    root = tmp_path / "runs"
    make_fake_sweep(str(root))
    readme = tmp_path / "R.md"
    readme.write_text(f"text\n<!-- geppo_lab.plot {root} : final -->\nstale\n<!-- end -->\nmore\n")
    plot.main(["--readme", str(readme)])
    text = readme.read_text()
    assert "stale" not in text and "| env | GePPO |" in text and text.endswith("<!-- end -->\nmore\n")
    assert tables.readme_blocks(text) == text
    bad = text.replace(str(root), str(tmp_path / "gone"))
    readme.write_text(bad)
    with pytest.raises(SystemExit, match="is not a directory"):
        plot.main(["--readme", str(readme)])
    assert readme.read_text() == bad


def test_remade_runs_have_the_numbers_the_readme_reported_before():
    """The runs made again after their logs were lost have, per seed, the average
    return that results/results.md reported at commit 9169646 (runs are deterministic)."""
    old = subprocess.run(["git", "show", "9169646:results/results.md"], cwd=HERE, capture_output=True, text=True)
    if old.returncode:
        pytest.skip(f"no git history here ({old.stderr.strip()})")
    before, env = {}, None
    for line in old.stdout.splitlines():
        env = line[3:] if line.startswith("## ") else env
        m = re.match(r"\| (GePPO|PPO|PPO-Adapt) \|.*\| ((?:\d+: -?[\d.]+(?:, )?)+) \|", line)
        if m:
            algo = {"GePPO": "geppo", "PPO": "ppo", "PPO-Adapt": "ppo-adapt"}[m.group(1)]
            for seed, value in re.findall(r"(\d+): (-?[\d.]+)", m.group(2)):
                before[env, algo, int(seed)] = value
    s = tables.summarise(os.path.join(HERE, "results", "runs"), seeds=range(5))    # seeds 5-9 came later
    now = {(env, algo, r["seed"]): f"{a:.1f}" for (env, algo), g in s["groups"].items()
           for r, a in zip(g["runs"], g["average"])}
    common = sorted(set(before) & set(now))
    # every shipped run in a v4 id is a remade one: 4 tasks x 3 algorithms x 5 seeds
    assert {k for k in now if k[0].endswith("-v4")} == set(common) and len(common) == 60 and len(before) > 80
    assert {k: now[k] for k in common} == {k: before[k] for k in common}


def test_the_extending_page_s_weight_scheme_works(monkeypatch):
    """docs/extending.md's worked example, nu_i proportional to 0.5^i over M = 4, as its code
    blocks are written: the scheme, its branch in policy_weights, its test; then the command
    line trains with it (cli.configure: M = 4 and Lemma 4's eps)."""
    section = read_doc("docs/extending.md").split("## A weight scheme")[1].split("\n## ")[0]
    scheme, branch, test = re.findall(r"```python\n(.*?)```", section, re.S)
    space = dict(vars(weights))
    exec(scheme, space)
    exec("def policy_weights(scheme, B, M_max=10, prune=0.01):\n" + branch
         + "    return real(scheme, B, M_max, prune)\n", space := {**space, "real": weights.policy_weights})
    monkeypatch.setattr(weights, "SCHEMES", space["SCHEMES"])
    monkeypatch.setattr(weights, "policy_weights", space["policy_weights"])
    monkeypatch.setitem(cli.CHOICES, "weights", space["SCHEMES"])
    tests = {"weights": weights, "np": __import__("numpy"), "pytest": pytest}
    exec(test, tests)
    [run_test] = [f for name, f in tests.items() if name.startswith("test_")]
    run_test()
    cfg = cli.configure(*cli.parse_args(["--weights", "halving"]))
    assert cfg.M == 4 and cfg.eps == pytest.approx(0.2 * 15 / 26) and f"{cfg.eps:.3f}" in section


def test_the_reset_protocols_prose_quotes_its_tables():
    """The numbers the reset protocol's prose types (in docs/results.md, and the README's sentence
    on it) are its refilled tables': every interval and every signed number of the prose is in
    one of the section's results blocks, so shipping more protocol runs and refilling the blocks
    fails this test until the prose is written again from the new numbers."""
    text = read_doc("docs/results.md")
    start = text.index("**The reset protocol.**")
    part = text[start:text.index("\n### ", start)]          # to the section's end: its summary too
    blocks = "".join(m.group(5) for m in tables.README_BLOCK.finditer(part))
    prose = tables.README_BLOCK.sub("", part)
    readme = read_doc("README.md")
    sentence = [p for p in readme.split("\n\n") if "reset protocol" in p and "results.md#" in p]
    assert len(sentence) == 1, "the README's headline says what the reset protocol does, once, with its link"
    words = " ".join((prose + " " + sentence[0]).split())
    # a number with its interval is the tables' pair (the change column gives it without "points"); a number
    # alone is one of the tables' numbers
    pairs = re.findall(r"([+-]\d+\.\d)( %| points) (\[[+-]\d+\.\d, [+-]\d+\.\d\])", words)
    alone = re.findall(r"([+-]\d+\.\d)(?= %| points)(?! %? ?(?:points )?\[)", words)
    stale = [f"{v}{unit} {ci}" for v, unit, ci in pairs if f"{v}{' %' if unit == ' %' else ''} {ci}" not in blocks]
    stale += [v for v in alone if v not in re.findall(r"[+-]\d+\.\d", blocks)]
    assert len(pairs) >= 5 and alone and not stale, \
        f"the reset protocol's prose quotes numbers its tables no longer hold ({stale}): write it again from them"
