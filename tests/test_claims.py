"""Every "m ± h" figure that the results summaries and notes quote is in a committed generated file,
and every verdict word beside it agrees with its interval (and, for "in every seed", with the
per-seed values of a generated Claims list).

The summaries: README.md, docs/results.md, docs/results/paper/README.md, docs/benchmarl.md and
every NOTES.md under docs/results. The generated files: each REPORT.md without the notes it copies
(``res-report``), each ``res-analyze --out`` table (softmax.md, continuation.md, horizon.md), each
docs script's committed output (``by_beta.py`` -> ``by_beta.md``, ``summary.py`` -> its
RESULTS.md), and two tables measured by hand
(MEASURED_TABLES). A quoted figure matches a generated one when both its mean and its half-width
are the generated ones rounded to the quote's decimals (a quote with no sign matches either sign:
"below by 117.49 ± 32.78").

Verdicts are read clause by clause (a sentence, or the part of one between semicolons or colons;
a table cell). A verdict word applies to the run of figures just before it in its clause, or,
when there is none, to the run just after it ("stays at" and "equals": after first), a run being
figures each at most 6 words (and no number, no negation) from the next and from the word. A
verdict word no figure of its clause took, at most 8 words before a colon, applies to every
figure after the colon ("it is below in the last four fifths: ..."). The words:
- "not distinguishable", "contains 0", "stays at", "sits at", "equals": the interval contains 0,
  |m| <= h;
- "distinguishable", "excludes 0": |m| > h (negated by "not", "no", "neither", "nor", "never");
- "below", "lower" / "above", "higher": a signed figure's interval lies below / above 0; an
  unsigned one ("by 9.55 ± 5.59") excludes 0; negated, a signed interval does not lie there;
- "in every seed", "in all three seeds": the figure is a row of a generated Claims list, and
  each of the row's per-seed values has the figure's sign.
"""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
SUMMARIES = [ROOT / "README.md", ROOT / "docs" / "results.md", RESULTS / "paper" / "README.md",
             ROOT / "docs" / "benchmarl.md", *sorted(RESULTS.rglob("NOTES.md"))]
ANALYSES = ("softmax.md", "continuation.md", "horizon.md")
# Tables measured once by hand and kept as written (random teams' returns, ± a standard error, and
# single default runs): not generated, but the only record of those measurements.
MEASURED_TABLES = [RESULTS / "defaults" / "README.md"]
# Figures whose source was never committed, each said so in its sentence: {(summary, figure): why}.
UNRECORDED = {
    ("docs/results/paper/covert_communication/NOTES.md", "24.00 ± 1.16"):
        "a scripted team's return, measured by hand on the 2026-12-16 code",
    **{("docs/results/predator_prey/NOTES.md", f): "the mpe2 40k stage's report, replaced by the 80k one"
       for f in ("3.3 ± 2.0", "1.4 ± 2.4", "2.0 ± 2.5", "1.9 ± 1.8")},
}
# Scripts that need the (discarded) checkpoints, so have no committed output; modules named _*.py
# (the Claims layout, docs/results/paper/_claims.py) are not scripts.
CHECKPOINT_SCRIPTS = {"behaviour.py"}

NUM = r"\d{1,3}(?:[ \u2009\u202f]\d{3})+(?:\.\d+)?|\d+(?:\.\d+)?"
FIGURE = re.compile(rf"(?<![\w.])([+\-−]?)({NUM}) ?± ?({NUM})")
NEGATION = re.compile(r"\b(?:not|no|neither|nor|never|none)\b", re.I)
VERDICT = re.compile(
    r"(?P<null>not distinguishabl[ey]|indistinguishable|contains? 0|includes? 0|\b(?:stays?|sits?) at\b|\bequals?\b)"
    r"|(?P<below>(?:distinguishably )?\b(?:below|lower)\b)"
    r"|(?P<above>(?:distinguishably )?\b(?:above|higher)\b)"
    r"|(?P<dist>distinguishabl[ey]|excludes? 0)"
    r"|(?P<seed>\bin (?:every|each) seed\b|\bin all (?:three|3) seeds\b)", re.I)
SENTENCE_END = re.compile(r"(?<=[.!?])\s+(?=[A-Z(*\[`\"−+\d])")
PART = re.compile(r"(;|:)\s")


@dataclass(frozen=True)
class Figure:
    sign: str  # "+", "-" or "" (none written)
    mean: float  # the written magnitude
    half: float
    decimals: tuple[int, int]  # of the mean and of the half-width, as written
    text: str

    @property
    def value(self) -> float:
        return -self.mean if self.sign == "-" else self.mean


def _number(text: str) -> tuple[float, int]:
    text = re.sub(r"[ \u2009\u202f]", "", text)
    return float(text), len(text.split(".")[1]) if "." in text else 0


def figures(text: str) -> list[tuple[int, int, Figure]]:
    """(start, end, figure) of every 'm ± h' in ``text``."""
    out = []
    for m in FIGURE.finditer(text):
        sign = {"+": "+", "-": "-", "−": "-"}.get(m.group(1), "")
        mean, dm = _number(m.group(2))
        half, dh = _number(m.group(3))
        out.append((m.start(), m.end(), Figure(sign, mean, half, (dm, dh), m.group(0))))
    return out


def rounds_to(quote: Figure, generated: Figure) -> bool:
    """Whether ``quote`` is ``generated`` rounded to the quote's decimals (sign: see the module)."""
    value = generated.value
    mean = value if quote.sign else abs(value)
    target = quote.value if quote.sign else quote.mean
    tol_m, tol_h = (0.5 * 10.0 ** -d + 1e-9 for d in quote.decimals)
    return abs(mean - target) <= tol_m and abs(generated.half - quote.half) <= tol_h


def report_without_notes(report: Path) -> str:
    """A REPORT.md's own text: the notes it copies from its NOTES.md removed."""
    text = report.read_text()
    notes = report.with_name("NOTES.md")
    if notes.exists() and notes.read_text().strip() in text:
        return text.replace(notes.read_text().strip(), "")
    return text[text.find("\n## Runs"):] if "\n## Runs" in text else text


def script_outputs() -> dict[Path, Path]:
    """{docs script: its committed output}, for every script of the paper reports (the ones that
    compare arms from the committed metrics)."""
    return {py: py.with_suffix(".md") for py in sorted((RESULTS / "paper").rglob("*.py"))
            if py.name not in CHECKPOINT_SCRIPTS and not py.name.startswith("_")}


def generated_texts() -> dict[Path, str]:
    out = {p: report_without_notes(p) for p in sorted(RESULTS.rglob("REPORT.md"))}
    out.update({p: p.read_text() for name in ANALYSES for p in sorted(RESULTS.rglob(name))})
    # every committed script output, the paper scripts' and any other (docs/results/pursuit/random_team.md)
    out.update({py.with_suffix(".md"): py.with_suffix(".md").read_text() for py in sorted(RESULTS.rglob("*.py"))
                if py.with_suffix(".md").exists()})
    # summary scripts that write a RESULTS.md beside themselves (docs/results/benchmarl/summary.py)
    out.update({p: p.read_text() for p in sorted(RESULTS.rglob("RESULTS.md"))})
    out.update({p: p.read_text() for p in MEASURED_TABLES})
    return out


@dataclass(frozen=True)
class Claim:
    figure: Figure
    per_seed: tuple[float, ...]
    row: str


def claims(texts: dict[Path, str]) -> list[Claim]:
    """Every row of a generated Claims list: '| quantity | arms | window | d ± h | verdict | per seed |'."""
    out = []
    for text in texts.values():
        for line in text.splitlines():
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if len(cells) != 6 or not re.fullmatch(rf"{FIGURE.pattern}(?: \(n=\d+\))?", cells[3]):
                continue
            per_seed = tuple(float(x.replace("−", "-")) for x in re.findall(r"s\d+: ([+\-−]?\d+(?:\.\d+)?)", cells[5]))
            out.append(Claim(figures(cells[3])[0][2], per_seed, line))
    return out


def clauses(text: str) -> list[tuple[int, str]]:
    """(line number, sentence) of a Markdown text: table cells, code lines, and the sentences of
    each paragraph or list item (its lines joined)."""
    out: list[tuple[int, str]] = []
    block: list[str] = []
    start = 0
    in_code = False

    def flush():
        joined = re.sub(r"\s+", " ", " ".join(block)).replace("*", "")
        out.extend((start, part) for part in SENTENCE_END.split(joined) if part.strip())
        block.clear()

    for i, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if stripped.startswith("```"):
            flush()
            in_code = not in_code
            continue
        if in_code or stripped.startswith("|"):
            flush()
            out.extend((i, cell) for cell in (stripped.strip("|").split("|") if not in_code else [stripped]))
            continue
        if not stripped or re.match(r"(?:[-*]|\d+\.) ", stripped) or stripped.startswith("#"):
            flush()
        if stripped:
            if not block:
                start = i
            block.append(stripped)
    flush()
    return out


def _near(gap: str, words: int = 6) -> bool:
    """Whether two things ``gap`` apart are beside each other: at most ``words`` words, no number."""
    return not re.search(r"\d", gap) and len(gap.split()) <= words


def _listed(gap: str) -> bool:
    """Whether two figures ``gap`` apart are one list: beside each other, no negation between."""
    return _near(gap) and not NEGATION.search(gap)


def _run_before(part: str, figs: list, ws: int, used: set[int]) -> list[int]:
    """The run of figures just before position ``ws``: each beside the next, the last beside ws."""
    i = max((j for j, (s, e, _) in enumerate(figs) if e <= ws), default=None)
    if i is None or i in used or not _near(part[figs[i][1]:ws]):
        return []
    run = [i]
    while run[0] > 0 and run[0] - 1 not in used and _listed(part[figs[run[0] - 1][1]:figs[run[0]][0]]):
        run.insert(0, run[0] - 1)
    return run


def _run_after(part: str, figs: list, we: int, nxt: int) -> list[int]:
    """The run of figures just after position ``we`` and before ``nxt`` (the next verdict word)."""
    after = [j for j, (s, e, _) in enumerate(figs) if s >= we and e <= nxt]
    if not after or not _near(part[we:figs[after[0]][0]]):
        return []
    run = [after[0]]
    while run[-1] + 1 in after and _listed(part[figs[run[-1]][1]:figs[run[-1] + 1][0]]):
        run.append(run[-1] + 1)
    return run


def _part_verdicts(part: str) -> tuple[list[tuple[Figure, str, bool]], list[tuple[str, bool, int]]]:
    """The verdicts of one clause (the module's rule), and its verdict words that no figure took
    (kind, negated, where the word ends)."""
    figs = figures(part)
    words = [(m.start(), m.end(), m.lastgroup) for m in VERDICT.finditer(part)]
    out, loose, used, prev_end = [], [], set(), 0
    for k, (ws, we, kind) in enumerate(words):
        negated = bool(NEGATION.search(part[prev_end:ws])) and kind != "null"
        prev_end = we
        nxt = words[k + 1][0] if k + 1 < len(words) else len(part)
        before, after = _run_before(part, figs, ws, used), _run_after(part, figs, we, nxt)
        # a verb ("stays at") names what follows it; a predicate ("distinguishable") what precedes it
        verb = re.match(r"(?:stays?|sits?|equals?)\b", part[ws:we], re.I)
        targets = (after or before) if verb else (before or after)
        used.update(targets)
        out.extend((figs[j][2], kind, negated) for j in targets)
        if not targets:
            loose.append((kind, negated, we))
    return out, loose


def verdicts(sentence: str) -> list[tuple[Figure, str, bool]]:
    """(figure, verdict kind, negated) for each verdict word of ``sentence`` and the figures it
    applies to: within each clause (between semicolons) by the module's rule; a verdict word that
    no figure of its own clause took, within 8 words before a colon (outside parentheses), applies
    to every figure after the colon."""
    out: list[tuple[Figure, str, bool]] = []
    heading: list[tuple[str, bool]] = []
    pieces = PART.split(sentence)
    for k in range(0, len(pieces), 2):
        part, sep = pieces[k], pieces[k + 1] if k + 1 < len(pieces) else ""
        found, loose = _part_verdicts(part)
        out.extend(found)
        out.extend((f, kind, neg) for _, _, f in figures(part) for kind, neg in heading)
        if sep == ":" and part.count("(") == part.count(")"):  # a colon outside parentheses
            heading = heading + [(kind, neg) for kind, neg, end in loose if _near(part[end:], words=8)]
    return out


def agrees(fig: Figure, kind: str, negated: bool, seed_claims: list[Claim]) -> str | None:
    """None when the verdict agrees with the figure's interval, else why not."""
    v, h = fig.value, fig.half
    if kind == "dist":
        kind, negated = ("null", False) if negated else ("dist", False)
    if kind == "null":
        return None if abs(v) <= h else "the interval excludes 0"
    if kind == "dist":
        return None if abs(v) > h else "the interval contains 0"
    if kind in ("below", "above"):
        if not fig.sign:
            return None if negated or fig.mean > h else "the interval contains 0"
        inside = v + h < 0 if kind == "below" else v - h > 0
        if negated:
            return None if not inside else f"the interval is {kind} 0"
        return None if inside else f"the interval is not {kind} 0"
    if kind == "seed":
        if negated:
            return None
        rows = [c for c in seed_claims if rounds_to(fig, c.figure) and c.per_seed]
        if not rows:
            return "no generated Claims row with per-seed values holds this figure"
        sign = 1.0 if (fig.value if fig.sign else rows[0].figure.value) > 0 else -1.0
        if any(all(sign * x > 0 for x in c.per_seed) for c in rows):
            return None
        return f"not every seed has its sign: {rows[0].row}"
    raise AssertionError(kind)


@pytest.fixture(scope="module")
def generated() -> list[Figure]:
    return [f for text in generated_texts().values() for _, _, f in figures(text)]


@pytest.fixture(scope="module")
def seed_claims() -> list[Claim]:
    return claims(generated_texts())


def _name(path: Path) -> str:
    return str(path.relative_to(ROOT))


@pytest.mark.parametrize("summary", SUMMARIES, ids=_name)
def test_every_quoted_figure_is_in_a_generated_file(summary, generated):
    missing = []
    for line, clause in clauses(summary.read_text()):
        for _, _, fig in figures(clause):
            if (_name(summary), fig.text) not in UNRECORDED and not any(rounds_to(fig, g) for g in generated):
                missing.append(f"{_name(summary)}:{line}: {fig.text}")
    assert not missing, "figures no generated file holds:\n" + "\n".join(missing)


@pytest.mark.parametrize("summary", SUMMARIES, ids=_name)
def test_every_verdict_agrees_with_its_interval(summary, seed_claims):
    wrong = []
    for line, clause in clauses(summary.read_text()):
        for fig, kind, negated in verdicts(clause):
            why = agrees(fig, kind, negated, seed_claims)
            if why:
                wrong.append(f"{_name(summary)}:{line}: {fig.text} ({'not ' if negated else ''}{kind}): {why}\n"
                             f"    {clause.strip()}")
    assert not wrong, "verdicts their intervals do not show:\n" + "\n".join(wrong)


def test_every_unrecorded_figure_is_still_quoted():
    quoted = {(_name(p), f.text) for p in SUMMARIES for _, clause in clauses(p.read_text()) for _, _, f in figures(clause)}
    assert set(UNRECORDED) <= quoted, f"no longer quoted, drop from UNRECORDED: {set(UNRECORDED) - quoted}"


@pytest.mark.parametrize("report", sorted(RESULTS.rglob("REPORT.md")), ids=_name)
def test_every_report_carries_its_notes_as_they_are(report):
    notes = report.with_name("NOTES.md")
    if not notes.exists():
        pytest.skip("no NOTES.md")
    carried = notes.read_text().strip() in report.read_text()
    assert carried, f"{_name(report)} does not carry its NOTES.md as it is: regenerate it"


@pytest.mark.parametrize("script", sorted(script_outputs()), ids=_name)
def test_every_docs_script_has_its_output_committed(script):
    assert script_outputs()[script].exists(), f"{_name(script)}: commit its printed output"


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(script_outputs()), ids=_name)
def test_every_docs_script_output_is_what_it_prints(script):
    """The committed output is the script's output on the committed metrics (about 15 s each: the
    imports of res_core)."""
    done = subprocess.run([sys.executable, str(script.relative_to(ROOT))], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout == script_outputs()[script].read_text(), f"{_name(script)}'s committed output is stale: rerun it"


# The checker itself, on hand-made sentences: each rule once right and once wrong.
@pytest.mark.parametrize("sentence, ok", [
    ("the gap is +6.65 ± 4.81, distinguishable", True),
    ("the gap is +6.65 ± 7.81, distinguishable", False),
    ("neither the return gap (+9.33 ± 26.91) nor the bias gap (−34.07 ± 53.64) was distinguishable", True),
    ("the return gap (+9.33 ± 6.91) and the bias gap (−34.07 ± 53.64) are not distinguishable", False),
    ("Q_tot stays at the cut return (+6.02 ± 4.42 over the last fifth", False),
    ("Q_tot is close to the cut return (+6.02 ± 4.42 over the last fifth, slightly above)", True),
    ("it is below at every β (−11.6 ± 11.9, −10.4 ± 1.5 and −3.7 ± 5.3)", False),
    ("at β = 0.5 it is below (−10.4 ± 1.5)", True),
    ("it is below the k-step value by 117.49 ± 32.78", True),
    ("it is below the continued value by 121.30 ± 297.45", False),
    ("it is never distinguishably below (+6.02 ± 4.42)", True),
    ("it is never distinguishably below (−6.02 ± 4.42)", False),
    ("−48.81 ± 22.12 in the second (distinguishable), then −44.11 ± 66.08 and −121.30 ± 297.45 (not distinguishable)",
     True),
])
def test_the_verdict_rules(sentence, ok):
    found = [agrees(f, kind, neg, []) for _, clause in clauses(sentence) for f, kind, neg in verdicts(clause)]
    assert found, "no verdict read"
    assert all(w is None for w in found) is ok, found


def test_the_figure_matching():
    gen = figures("+20613.06 ± 17804.84 and -117.49 ± 32.78")
    assert rounds_to(figures("+20 613 ± 17 805")[0][2], gen[0][2])
    assert not rounds_to(figures("+20 614 ± 17 805")[0][2], gen[0][2])
    assert rounds_to(figures("117.49 ± 32.78")[0][2], gen[1][2])  # no sign: either
    assert not rounds_to(figures("+117.49 ± 32.78")[0][2], gen[1][2])
    assert rounds_to(figures("−117.5 ± 32.8")[0][2], gen[1][2])
