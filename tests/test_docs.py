"""The README, CONTRIBUTING.md and docs/: links resolve, results pages name their command, names exist.

Checked: every relative link (and image) in ``README.md``, ``CONTRIBUTING.md`` and ``docs/**/*.md``
resolves to a file, and its ``#anchor`` to a heading of that file (GitHub's slugs); every results
page (``docs/results/*.md``) names the command that wrote it (the "Written by:" line of
``jnd_patch.pages.write_page``) and that command's script exists; the modules, files and
``jnd_patch.`` names the docs mention exist; no absolute machine path appears; the README is at
most 250 lines, opens with exactly its two commands in one fenced block, and its quickstart runs;
the examples of ``docs/extending.md`` (a ranker with an option, a paradigm with its own ``Options``) run.
Planted-bug check: rename ``docs/errors.md`` and ``test_relative_links_resolve`` fails.
"""

from __future__ import annotations

import ast
import re
import sys
import types
from pathlib import Path

import pytest
from shipped import SHIPPED

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "docs" / "results"
DOCS = [README, ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").rglob("*.md"))]
PROSE = [p for p in DOCS if RESULTS not in p.parents]  # the results pages are written by scripts

FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.M | re.S)
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})[ \t]+(.+?)[ \t]*#*[ \t]*$", re.M)
ABSOLUTE = re.compile(r"/(?:work|root|home)/")
WRITTEN_BY = re.compile(r"^- Written by: `([^`]+)`[ \t]*$", re.M)
PATHS = re.compile(r"(?<![\w/.-])((?:jnd_patch|benchmarks|examples|scripts|tests|checkpoints)/[\w./*-]*)")
PLACEHOLDER = re.compile(r"\b[A-Z]{2,}\b")  # benchmarks/NAME.py: a name to fill in, not a file
MODULES = re.compile(r"python -m (jnd_patch(?:\.\w+)+)")
NAMES = re.compile(r"`(jnd_patch(?:\.\w+)+)(?=[`(])")  # a code span naming a module, function, class


def prose(path: Path) -> str:
    """The text outside fenced code blocks (a ``#`` line in a bash block is no heading)."""
    return FENCE.sub("", path.read_text())


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: markup dropped, lower case, punctuation dropped, spaces -> '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading).strip().lower()  # a link: its text
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, title in HEADING.findall(prose(path)):
        base = slug(title)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[str]:
    return [t for t in LINK.findall(prose(path)) if not re.match(r"[a-z][\w+.-]*:", t)]  # not http:, mailto:


def test_the_docs_are_there():
    names = {p.relative_to(ROOT).as_posix() for p in DOCS}
    assert {"README.md", "CONTRIBUTING.md", "docs/how-it-works.md", "docs/training.md", "docs/rollouts.md",
            "docs/real-checkpoints.md", "docs/errors.md", "docs/extending.md"} <= names, names


def test_slugs_follow_github():
    assert slug("Stale-KV reuse (`soft`, `strict_guarded`)") == "stale-kv-reuse-soft-strict_guarded"
    assert slug("What Action-JND buys here (trained policies)") == "what-action-jnd-buys-here-trained-policies"
    assert slug("The import rule (rooms)") == "the-import-rule-rooms"


REGENERATED = ("python -m jnd_patch.libero.paired ", "python examples/libero_rollout.py --merge ")


def _pages_on_committed_records() -> list[Path]:
    """Results pages whose command only reads rollout records kept in the repository."""
    out = []
    for page in sorted(RESULTS.glob("*.md")):
        found = WRITTEN_BY.findall(page.read_text())
        if found and found[0].startswith(REGENERATED) and "docs/results/records/" in found[0]:
            out.append(page)
    return out


@pytest.mark.parametrize("page", _pages_on_committed_records(), ids=lambda p: p.name)
def test_a_page_on_committed_records_regenerates_identically(page: Path, tmp_path: Path):
    """The closed-loop tables are the scripts' output on the committed records, not an edit: rerunning
    the page's own command (from the repository root, into a scratch file) gives the same page but
    for the commit and machine lines. Fails if a number on the page is changed by hand or the records
    and the page are committed out of step (regenerate the page from the records you commit)."""
    import shlex
    import subprocess

    argv = shlex.split(WRITTEN_BY.findall(page.read_text())[0])
    argv[argv.index("--markdown") + 1] = str(tmp_path / page.name)
    subprocess.run([sys.executable, *argv[1:]], cwd=ROOT, check=True, capture_output=True, timeout=300)

    def body(text: str) -> list[str]:
        return [line for line in text.splitlines() if not line.startswith(("- Commit:", "- Machine:", "- Written by:"))]

    assert body((tmp_path / page.name).read_text()) == body(page.read_text())


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(doc: Path):
    broken = []
    for target in links(doc):
        file, _, anchor = target.partition("#")
        dest = (doc.parent / file).resolve() if file else doc
        if not dest.exists():
            broken.append(f"{target}: no file {dest.relative_to(ROOT) if ROOT in dest.parents else dest}")
        elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
            broken.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not broken, broken


def test_every_results_page_names_the_command_that_wrote_it():
    pages = sorted(RESULTS.glob("*.md"))
    assert pages, "docs/results/ holds no page"
    for page in pages:
        found = WRITTEN_BY.findall(page.read_text())
        assert len(found) == 1, f"{page.name}: no '- Written by: `COMMAND`' line (write it with jnd_patch.pages)"
        words = found[0].split()
        if words[:2] == ["python", "-m"]:
            module = ROOT.joinpath(*words[2].split("."))
            assert module.with_suffix(".py").is_file() or (module / "__main__.py").is_file(), found[0]
        else:
            assert words[0] in ("python", "bash") and (ROOT / words[1]).is_file(), f"{page.name}: {found[0]}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_absolute_machine_paths(doc: Path):
    hits = [line for line in doc.read_text().splitlines() if ABSOLUTE.search(line)]
    assert not hits, hits


def _defined(module: Path) -> set[str]:
    """Top-level names a module defines, imports or lists in ``__all__``."""
    tree = ast.parse(module.read_text())
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def _resolves(dotted: str) -> bool:
    """``jnd_patch.a.b.Name[.attr]``: the longest module prefix exists and defines ``Name``."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        base = ROOT.joinpath(*parts[:cut])
        module = base.with_suffix(".py") if base.with_suffix(".py").is_file() else base / "__init__.py"
        if module.is_file():
            rest = parts[cut:]
            return not rest or rest[0] in _defined(module) or (base / f"{rest[0]}.py").is_file()
    return False


@pytest.mark.parametrize("doc", PROSE, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_named_modules_files_and_names_exist(doc: Path):
    text = doc.read_text()
    missing = [m for m in MODULES.findall(text) if not ROOT.joinpath(*m.split(".")).with_suffix(".py").is_file()]
    for path in PATHS.findall(text):
        path = path.rstrip(".,:;")
        if PLACEHOLDER.search(path):
            continue
        if not ((ROOT / path).exists() if "*" not in path else any(ROOT.glob(path))):
            missing.append(path)
    missing += [name for name in NAMES.findall(text) if not _resolves(name)]
    assert not missing, missing


def test_readme_is_short_and_opens_with_its_two_commands():
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; move prose into docs/"
    assert lines[0].startswith("# ") and lines[1] == "" and lines[2] == "```bash", lines[:3]
    end = lines.index("```", 3)
    commands = lines[3:end]
    assert len(commands) == 2, commands
    assert commands[0].startswith("python3 -m venv .venv && ") and "examples/libero_rollout.py" in commands[0]
    assert f"--model checkpoints/{SHIPPED['oft'].name} " in commands[0] and "--out out/main" in commands[0]
    assert commands[1] == "bash scripts/test.sh"
    assert "jnd-patch-train" not in text


def test_readme_quickstart_runs(monkeypatch, capsys):
    """The quickstart, executed as the README shows it, from the repository root."""
    section = README.read_text().split("\n## Quickstart", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(ROOT)
    exec(compile(code, "README.md quickstart", "exec"), {"__name__": "__quickstart__"})
    printed = [line for line in capsys.readouterr().out.splitlines() if line[:2] in ("0 ", "1 ", "2 ")]
    assert len(printed) == 3 and printed[0].startswith("0 (8, 7) 0 full computation")
    assert printed[1].startswith("1 (8, 7) 448") and printed[2].startswith("2 (8, 7) 448")


def _section_code(doc: Path, heading: str) -> str:
    """The first python block under ``## heading`` of ``doc``."""
    section = doc.read_text().split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def _run_as_module(code: str, name: str, monkeypatch) -> dict:
    """``code`` run as the module ``name`` (in ``sys.modules``, as dataclasses need), not inheriting this file's
    ``from __future__`` flags; its namespace."""
    module = types.ModuleType(name)
    monkeypatch.setitem(sys.modules, name, module)
    exec(compile(code, name, "exec", dont_inherit=True), module.__dict__)
    return module.__dict__


def test_extending_ranker_example_runs(monkeypatch, capsys):
    """docs/extending.md's ranker example, executed as the page shows it (the name it registers is dropped after)."""
    from jnd_patch.rankers import RANKERS

    code = _section_code(ROOT / "docs" / "extending.md", "Your own ranker")
    monkeypatch.chdir(ROOT)
    try:
        _run_as_module(code, "extending_ranker", monkeypatch)
    finally:
        RANKERS.pop("stable_small", None)
    out = capsys.readouterr().out
    assert "LeastAttendedByLastRow(name='my_last_row') pruned 128" in out
    assert "StableAndSmall(norm_weight=0.5) pruned 128" in out


def test_extending_paradigm_example_runs(monkeypatch):
    """docs/extending.md's paradigm module (its relative imports made absolute), listed in PARADIGMS as the page
    says, patches a shipped policy, and its option is refused under another policy naming it."""
    import numpy as np

    import jnd_patch
    from jnd_patch.paradigms import PARADIGMS

    code = _section_code(ROOT / "docs" / "extending.md", "A new paradigm")
    code = code.replace("from .. import", "from jnd_patch import").replace("from ..", "from jnd_patch.")
    code = code.replace("from .", "from jnd_patch.paradigms.")
    namespace = _run_as_module(code, "extending_paradigm", monkeypatch)
    monkeypatch.setitem(PARADIGMS, "stable_ranked", namespace["StableRankedReuse"])  # = adding it to _CLASSES
    with pytest.raises(jnd_patch.SettingsError, match="min_similarity is read by policy 'stable_ranked', not by"):
        jnd_patch.PatchSettings(policy="strict_guarded", min_similarity=0.9)
    policy = jnd_patch.load_policy(str(SHIPPED["openvla"]))
    frame = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    with jnd_patch.apply(policy.model, policy="stable_ranked", ratio=0.5, ranker="vla_cache",
                         min_similarity=0.95) as handle:
        reused = []
        for _ in range(3):
            frame[:28, :28] = 255 - frame[:28, :28]
            policy.predict([frame], "pick up the alphabet soup and place it in the basket")
            reused.append(max(handle.last_step.reused.values()))
    assert reused[0] == 0 and reused[1] == reused[2] == 128  # a first step in full, then the budget


def test_every_module_is_in_the_package_map():
    """CONTRIBUTING.md's package map names every module of the package (a new one is added to it)."""
    text = (ROOT / "CONTRIBUTING.md").read_text()
    modules = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "jnd_patch").rglob("*.py"))
    missing = [m for m in modules if f"`{m}`" not in text]
    assert not missing, f"add these to CONTRIBUTING.md's package map: {missing}"
