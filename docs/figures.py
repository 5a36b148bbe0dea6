"""Regenerate the README's figure and table, and check the README's example and the docs' links.

The full run, as the README's figure and table were made (two 200 s runs of the paper's
peel_off scenario, float32, on the CPU; 2.5 minutes on a 2-core CPU):

    python docs/figures.py --write-readme

writes docs/figures/peel_off_noise_off_200s.png (the `overview.png` of
`coopctl simulate peel_off --no-noise`), prints the table of that run and of
`coopctl simulate peel_off --seed 0` (the paper's noise powers), and with --write-readme puts
the table into README.md between its `figures.py` markers. A quick try, nothing in the tree:

    python docs/figures.py --duration 0.2 --figures /tmp/figs --runs /tmp/runs

`--check-example` runs the README's Python block in a fresh interpreter in a temporary
folder; `--check-links` checks that every relative link in README.md, docs/*.md and
benchmarks/README.md names a file or folder that exists, and a heading where it names one.
Either check runs no simulation unless `--table` asks for one too.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BEGIN = "<!-- figures.py: table begin (python docs/figures.py --write-readme) -->"
END = "<!-- figures.py: table end -->"
ROWS = (  # (label, extra simulate options, makes the figure)
    ("`coopctl simulate --no-noise`", ["--no-noise"], True),
    ("`coopctl simulate` (seed 0, the paper's noise powers)", ["--seed", "0"], False),
)
DOCS = ("README.md", "docs/user-guide.md", "docs/files.md", "docs/model.md", "benchmarks/README.md")


def simulate(python: str, runs: Path, name: str, options: list[str], duration: float) -> dict:
    """Run `coopctl simulate peel_off` into runs/name/ and return its summary.json."""
    out = runs / name / "run.npz"
    cmd = [python, "-m", "coopctl", "simulate", "peel_off", "--duration", f"{duration:g}", "--out", str(out), *options]
    print("+", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads((out.parent / "summary.json").read_text())


def _g(x: float | None, unit: str = "", digits: int = 3) -> str:
    """A number to `digits` significant digits with its unit, as the README's table writes it.

    None (a metric the run was too short for) is a dash; 0 is written without its unit.
    """
    if x is None:
        return "—"
    if x == 0:
        return "0"
    if abs(x) < 1e-3:
        mantissa, exponent = f"{x:.1e}".split("e")
        text = f"{mantissa}e{int(exponent)}"
    else:
        text = f"{x:.{digits}g}"
    return f"{text} {unit}".rstrip()


def _mm(x: float | None) -> float | None:
    """Metres to millimetres, None kept."""
    return None if x is None else 1e3 * x


def table(summaries: list[dict], duration: float) -> list[str]:
    """The README's table: one row a run, the metrics of each summary.json."""
    device = summaries[0]["provenance"]["device"].split(":")[0].upper()
    dtype = "float64" if summaries[0]["provenance"]["x64"] else "float32"
    lines = [f"| run ({duration:g} s, {dtype}, {device}) | RMS force error x / z | RMS depth error "
             "| depth at 1.5 s | overshoot | max internal force |", "|---|---|---|---|---|---|"]
    for (label, _, _), s in zip(ROWS, summaries):
        m = s["metrics"]
        cells = [label, f"{_g(m['rms_force_error_x'])} / {_g(m['rms_force_error_z'], 'N')}",
                 _g(_mm(m["rms_depth_error"]), "mm", 2), _g(_mm(m["depth_at_1.5s"]), "mm"),
                 _g(_mm(m["depth_overshoot"]), "mm"), _g(m["max_internal_force"], "N", 2)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def write_between_markers(path: Path, lines: list[str]) -> None:
    """Replace what lies between the BEGIN and END marker lines of `path` with `lines`."""
    text = path.read_text().splitlines()
    try:
        a, b = text.index(BEGIN), text.index(END)
    except ValueError:
        sys.exit(f"{path}: no figures.py markers ({BEGIN!r} ... {END!r})")
    path.write_text("\n".join(text[:a + 1] + lines + text[b:]) + "\n")


def anchors(path: Path) -> set[str]:
    """GitHub's anchors of a markdown file's headings (outside code blocks)."""
    found, fenced = set(), False
    for line in path.read_text().splitlines():
        fenced ^= line.startswith("```")
        if not fenced and re.match(r"#+ ", line):
            title = line.lstrip("#").strip().lower()
            found.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return found


def links(path: Path) -> list[str]:
    """Relative links of a markdown file (`[text](target)`, images too) that name no file or heading."""
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
        if re.match(r"[a-z]+:", target):
            continue
        name, _, anchor = target.partition("#")
        dest = path.parent / name if name else path
        if not dest.exists() or (anchor and dest.suffix == ".md" and anchor not in anchors(dest)):
            bad.append(f"{path.relative_to(ROOT)}: {target}")
    return bad


def run_example(python: str) -> None:
    """Run the first ```python block of README.md in a fresh interpreter in a temporary folder."""
    block = re.search(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    if block is None:
        sys.exit("README.md: no ```python block")
    with tempfile.TemporaryDirectory() as tmp:
        print("+ the README's Python example", flush=True)
        subprocess.run([python, "-c", block.group(1)], check=True, cwd=tmp)


def figures(a: argparse.Namespace) -> None:
    """Run both simulations, copy the noise-free overview, print (and maybe write) the table."""
    runs = Path(a.runs) if a.runs else Path(tempfile.mkdtemp(prefix="coopctl_figures_"))
    summaries = []
    for _, options, makes_figure in ROWS:
        name = "noise_off" if makes_figure else "noise_on"
        summaries.append(simulate(a.python, runs, name, options, a.duration))
        if makes_figure:
            dest = Path(a.figures) / f"peel_off_noise_off_{a.duration:g}s.png"
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(runs / name / "overview.png", dest)
            print("wrote", dest)
    lines = table(summaries, a.duration)
    print("\n".join(lines))
    if a.write_readme:
        write_between_markers(ROOT / "README.md", lines)
        print("wrote the table into README.md")


def main(argv: list[str] | None = None) -> None:
    """Parse the options and do what they ask (by default: the figure and the table)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=200.0, help="seconds of each run [200, the paper's]")
    p.add_argument("--figures", default=str(ROOT / "docs" / "figures"), help="folder of the figure [docs/figures]")
    p.add_argument("--runs", default="", help="folder for the two runs [a new temporary folder]")
    p.add_argument("--python", default=sys.executable, help="interpreter with coopctl installed [this one]")
    p.add_argument("--write-readme", action="store_true", help="put the table into README.md between its markers")
    p.add_argument("--table", action="store_true", help="make the figure and table (the default unless a check is asked for)")
    p.add_argument("--check-example", action="store_true", help="run the README's Python example")
    p.add_argument("--check-links", action="store_true", help="check the relative links of the docs")
    a = p.parse_args(argv)
    if a.write_readme and a.duration != 200.0:
        sys.exit("--write-readme: the README's table is of 200 s runs; leave --duration out")
    if a.check_links:
        bad = [b for doc in DOCS for b in links(ROOT / doc)]
        print("\n".join(bad) if bad else f"links: all relative links in {len(DOCS)} files resolve")
        if bad:
            sys.exit(1)
    if a.check_example:
        run_example(a.python)
    if a.table or a.write_readme or not (a.check_links or a.check_example):
        figures(a)


if __name__ == "__main__":
    main()
