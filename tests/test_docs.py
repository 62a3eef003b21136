"""The user documentation stays true to the code: docs/configuration.md is generated from
hmpnm_petsc/core/config.py and current; README.md and the pages written by hand name only options,
configuration keys, scripts, files and sections that exist."""
import dataclasses
import os
import re
import tomllib

import pytest

from conftest import ROOT

from hmpnm_petsc.cli import OWN_OPTIONS
from hmpnm_petsc.core import config, config_doc

REGENERATE = "regenerate it: .venv/bin/python -m hmpnm_petsc.core.config_doc --write"
# README.md and the pages about using the program (the generated one included).
USER_PAGES = ("README.md", "docs/install.md", "docs/configuration.md", "docs/running.md",
              "docs/solvers.md", "docs/paraview.md", "docs/scripts.md")


def _read(rel: str) -> str:
    with open(os.path.join(ROOT, rel), encoding="utf-8") as fh:
        return fh.read()


def _keys():
    """(section, field) for every key of the configuration."""
    for section, cls in config_doc.sections():
        for f in dataclasses.fields(cls):
            yield section, f


# ------------------------------------------------------------------ docs/configuration.md

def test_configuration_page_is_generated_and_current():
    page = _read(config_doc.PAGE)
    assert page == config_doc.render(), f"{config_doc.PAGE} differs from hmpnm_petsc/core/config.py: {REGENERATE}"


def test_every_key_is_in_the_page_with_its_default():
    page = _read(config_doc.PAGE)
    rows = {}
    for line in page.splitlines():
        m = re.match(r"\| `([a-z_]+)\.([a-z0-9_]+)` \| (\w+) \| `([^`]*)` \| ([^|]+) \| (.+) \|", line)
        if m:
            rows[(m.group(1), m.group(2))] = m
    missing, wrong = [], []
    for section, f in _keys():
        row = rows.get((section, f.name))
        if row is None:
            missing.append(f"{section}.{f.name}")
            continue
        shown = tomllib.loads(f"v = {row.group(4)}")["v"]
        if shown != f.default or type(shown) is not type(f.default):
            wrong.append(f"{section}.{f.name}: page {row.group(4)}, config.py {f.default!r}")
        assert row.group(5).strip(), f"{section}.{f.name} has no unit column"
    assert not missing, f"keys missing from {config_doc.PAGE}: {missing}; {REGENERATE}"
    assert not wrong, f"defaults differ: {wrong}; {REGENERATE}"
    assert len(rows) == len(list(_keys())), f"{config_doc.PAGE} has keys config.py lacks; {REGENERATE}"


def test_every_key_has_a_meaning():
    undocumented = []
    for section, cls in config_doc.sections():
        comments = config_doc.field_comments(cls)
        for f in dataclasses.fields(cls):
            if not comments.get(f.name):
                undocumented.append(f"{section}.{f.name}")
    assert not undocumented, f"give these fields a #: comment in config.py: {undocumented}"


def test_comments_and_checks_are_read_from_the_source():
    lattice = config_doc.field_comments(config.LatticeConfig)
    assert lattice["grain_radius"].startswith("a [m]")
    rebuild = config_doc.field_comments(config.SolverConfig)["flow_pc_rebuild"]
    assert "(and 3 more)" in rebuild and rebuild.endswith("0 = every solve")       # continuation lines
    assert config_doc.unit_of(lattice["grain_radius"]) == "m"
    assert config_doc.unit_of(config_doc.field_comments(config.FluidsConfig)["mu_in"]) == "Pa s"
    checks = config_doc.checks()
    assert checks["lattice.n"] == ["must be >= 4"]
    assert any("when mechanics.enabled" in c for c in checks["mechanics.h0"])
    for key in checks:
        section, name = key.split(".")
        assert name in {f.name for f in dataclasses.fields(dict(config_doc.sections())[section])}, key


def test_generator_prints_the_page(capsys):
    assert config_doc.main([]) == 0
    assert capsys.readouterr().out == config_doc.render()


# ------------------------------------------------------------------ README and the hand-written pages

def test_readme_opens_with_the_two_commands_and_stays_short():
    text = _read("README.md")
    first = re.search(r"```bash\n(.*?)```", text, re.S).group(1).splitlines()
    assert [line.split("#")[0].strip() for line in first] == ["make demo", "make test"]
    assert 70 <= len(text.splitlines()) <= 95, "README.md is about 80 lines; put reference material in docs/"


def _spans(text: str):
    """Command-like text of a page: every line of a fenced block and every inline code span."""
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, re.S):
        yield from block.splitlines()
    yield from re.findall(r"`([^`\n]+)`", re.sub(r"```.*?```", "", text, flags=re.S))


def _anchor(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _headings(text: str) -> list[str]:
    text = re.sub(r"```.*?```", "", text, flags=re.S)            # a "# comment" in a code block is no heading
    return [line.lstrip("#").strip().replace("`", "") for line in text.splitlines() if line.startswith("#")]


@pytest.mark.parametrize("page", USER_PAGES)
def test_links_lead_somewhere(page):
    text = _read(page)
    folder = os.path.dirname(os.path.join(ROOT, page))
    broken = []
    for target, anchor in re.findall(r"\]\(([^)#\s]*)(#[^)\s]*)?\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        path = os.path.normpath(os.path.join(folder, target)) if target else os.path.join(ROOT, page)
        if not os.path.exists(path):
            broken.append(target)
        elif anchor and path.endswith(".md"):
            with open(path, encoding="utf-8") as fh:
                if anchor[1:] not in {_anchor(h) for h in _headings(fh.read())}:
                    broken.append(target + anchor)
    assert not broken, f"{page}: links to nothing: {broken}"


@pytest.mark.parametrize("page", USER_PAGES)
def test_named_sections_exist(page):
    """'docs/running.md, "Long runs"' and 'docs/model.md section 13' name something that is there."""
    text = re.sub(r"\s+", " ", _read(page))
    missing = []
    for name, section in re.findall(r"((?:docs/)?[\w.-]+\.md), \"([^\"]+)\"", text):
        rel = name if name.startswith("docs/") or name == "README.md" else f"docs/{name}"
        target = _read(rel)
        if not any(h.startswith(section) for h in _headings(target)) and f"**{section}" not in target:
            missing.append(f"{name}, \"{section}\"")
    model = _headings(_read("docs/model.md"))
    for number in re.findall(r"docs/model\.md,? (?:sections? )?(\d+)", text):
        if not any(h.startswith(f"{number}.") for h in model):
            missing.append(f"docs/model.md section {number}")
    assert not missing, f"{page} names sections that do not exist: {missing}"


@pytest.mark.parametrize("page", USER_PAGES)
def test_hmpnm_commands_use_real_options_and_keys(page):
    known = {(s, f.name) for s, f in _keys()}
    wrong = []
    for span in _spans(_read(page)):
        for m in re.finditer(r"\bhmpnm (run|sweep|info|plot)\b(.*)", span):
            command, rest = m.group(1), m.group(2).split(" #")[0]
            valued, flags = OWN_OPTIONS[command]
            for option in re.findall(r"(?<![\w-])--[a-z][a-z-]*", rest):
                if option not in valued | flags:
                    wrong.append(f"hmpnm {command} {option}")
            for section, key in re.findall(r"--set[ =]['\"]?([A-Za-z_]+)\.([A-Za-z_0-9]+)=", rest):
                if section not in ("section", "SECTION") and (section, key) not in known:
                    wrong.append(f"--set {section}.{key}")
    assert not wrong, f"{page}: options or keys the code does not have: {wrong}"


def _script_options(name: str) -> set[str]:
    source = _read(f"scripts/{name}")
    return set(re.findall(r"add_argument\(\s*\"(--[a-z0-9-]+)\"", source)) | {"--help"}


def test_every_script_is_documented_with_real_options():
    page = _read("docs/scripts.md")
    scripts = sorted(n for n in os.listdir(os.path.join(ROOT, "scripts")) if n.endswith((".py", ".sh")))
    undocumented = [n for n in scripts if f"scripts/{n}" not in page]
    assert not undocumented, f"docs/scripts.md does not describe {undocumented}"
    wrong = []
    for rel in USER_PAGES:
        for span in _spans(_read(rel)):
            for m in re.finditer(r"scripts/([a-z_][a-z0-9_]*\.py)\b(.*)", span):
                name, rest = m.group(1), m.group(2).split(" #")[0].split(" -- ")[0]
                if not os.path.exists(os.path.join(ROOT, "scripts", name)):
                    wrong.append(f"{rel}: scripts/{name} does not exist")
                    continue
                for option in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", rest):
                    if option not in _script_options(name):
                        wrong.append(f"{rel}: scripts/{name} {option}")
    assert not wrong, f"scripts or options that do not exist: {wrong}"


@pytest.mark.parametrize("page", USER_PAGES)
def test_hmpnm_command_lines_parse(page):
    """Every `hmpnm ...` line of a bash block is a command line the CLI accepts (nothing is run)."""
    import shlex
    from hmpnm_petsc.cli import _parser, split_arguments
    refused = []
    for block in re.findall(r"```bash\n(.*?)```", _read(page), re.S):
        for line in block.splitlines():
            m = re.search(r"\bhmpnm (run|sweep|info|plot)\b(.*)", line.split(" #")[0])
            if not m:
                continue
            words = shlex.split(m.group(2))
            try:
                own, _ = split_arguments(m.group(1), words)
                _parser().parse_args([m.group(1)] + own)
            except (SystemExit, ValueError) as exc:
                refused.append(f"{line.strip()} ({exc})")
    assert not refused, f"{page}: command lines hmpnm refuses: {refused}"
