"""The README's dependency list is pyproject's (#20: it had listed 7 of the 12).

README "## Requirements" holds one bullet per core dependency, ``- `name>=x`: why``, and one
per extra, ``- `[extra]`: `req`, `req`: what for`` (``[other]`` for an extra that includes
another). Both directions are checked, the version bounds included; a failure prints the
bullets pyproject asks for."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")       # Python 3.11+
REPO = Path(__file__).resolve().parents[2]
CORE = re.compile(r"^- `(?P<req>[A-Za-z0-9][^`]*)`(?::|$)")
EXTRA = re.compile(r"^- `\[(?P<extra>[\w-]+)\]`: (?P<reqs>`[^`]+`(?:, `[^`]+`)*)(?::|$)")
SELF = re.compile(r"^bowdend\[(?P<extras>[^\]]+)\]$")


def project() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]


def norm(req: str) -> str:
    """``Name_x >= 1.0 , <2`` -> ``name-x>=1.0,<2``; ``bowdend[a,b]`` -> ``[a]``, ``[b]`` (joined by |)."""
    req = req.replace(" ", "")
    m = SELF.match(req)
    if m:
        return "|".join(f"[{e}]" for e in m["extras"].split(","))
    name = re.match(r"[A-Za-z0-9._-]+", req)
    assert name, req
    return re.sub(r"[-_.]+", "-", name.group(0).lower()) + req[name.end():]


def expected() -> tuple[list[str], dict[str, list[str]]]:
    proj = project()
    core = [norm(r) for r in proj["dependencies"]]
    extras = {k: [x for r in v for x in norm(r).split("|")] for k, v in proj["optional-dependencies"].items()}
    return core, extras


def readme_lists(text: str) -> tuple[list[str], dict[str, list[str]]]:
    start = text.index("\n## Requirements\n")
    end = text.find("\n## ", start + 1)
    section = text[start:end if end > 0 else None]
    core: list[str] = []
    extras: dict[str, list[str]] = {}
    for line in section.splitlines():
        m = EXTRA.match(line)
        if m:
            assert m["extra"] not in extras, f"README lists [{m['extra']}] twice"
            extras[m["extra"]] = [norm(r) if not r.startswith("[") else r for r in re.findall(r"`([^`]+)`", m["reqs"])]
            continue
        m = CORE.match(line)
        if m:
            core.append(norm(m["req"]))
    return core, extras


def bullets(core: list[str], extras: dict[str, list[str]]) -> str:
    """The bullets pyproject asks for (each still needs its "what for" after the last colon)."""
    lines = [f"- `{r}`: …" for r in core]
    lines += [f"- `[{k}]`: " + ", ".join(f"`{r}`" for r in v) + ": …" for k, v in extras.items()]
    return "\n".join(lines)


def test_readme_lists_what_pyproject_installs():
    want_core, want_extras = expected()
    got_core, got_extras = readme_lists((REPO / "README.md").read_text())
    hint = "README.md ## Requirements must list, as pyproject.toml has them:\n" + bullets(want_core, want_extras)
    assert sorted(got_core) == sorted(want_core), hint
    assert {k: sorted(v) for k, v in got_extras.items()} == {k: sorted(v) for k, v in want_extras.items()}, hint


def test_all_is_every_extra_and_test_installs_all():
    """The README's test command (`pip install -e '.[test]'`) installs everything; [all] is every
    extra (a new extra left out of [all] would be missing from CI's venv)."""
    _, extras = expected()
    others = set(extras) - {"all", "test"}
    assert set(extras["all"]) == {f"[{e}]" for e in others}
    assert "[all]" in extras["test"]


def test_the_core_has_none_of_the_heavy_packages():
    core, extras = expected()
    names = {re.match(r"[a-z0-9-]+", r).group(0) for r in core}
    for heavy in ("scipy", "matplotlib", "foxglove-sdk", "rich", "pyarrow"):
        assert heavy not in names
        assert any(r.startswith(heavy) for k, v in extras.items() if k not in ("all", "test") for r in v), heavy


def test_the_parser_reads_both_kinds_of_bullet():
    text = ("# x\n\n## Requirements\n\n- `python_can >= 4.3`: the bus\n- `[live]`: `foxglove-sdk>=0.30,<0.31`: "
            "`run --live`\n- `[all]`: `[live]`: every extra\n- not a bullet `x`\n\n## Next\n- `numpy`: elsewhere\n")
    assert readme_lists(text) == (["python-can>=4.3"], {"live": ["foxglove-sdk>=0.30,<0.31"], "all": ["[live]"]})
