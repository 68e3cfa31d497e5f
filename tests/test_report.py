"""`fit --report`'s progress: its own lines once the fit has ended (the panels it renders, their
tiles), never the fit's last line repeated while the report renders (issue 34c: the log said "24
evaluations ... at most 34095 s left" for 40 s, and read as a hang)."""

import io
import re
import time

from usdfog.progress import Phases

from fitting import run, setup
from test_fit import LAMPS_TRUTH, _lamp_patterns

PANEL = r"the (initial|fitted) panel \((1|2) of 2\)"


def test_phases_close_the_line_before_and_keep_a_phase_s_start():
    """A new label closes the phase before it, heartbeat included: nothing of it prints after the next
    phase's first line; the first phase's time runs from the Phases' start (the set-up included), and
    a phase that comes back counts its elapsed time from its first start."""
    log = io.StringIO()
    phases = Phases(stream=log, every=0.05)
    time.sleep(0.2)                   # the set-up before the fit's first trial
    phases.update("fit", "3 evaluations (budget 10), objective 0.5", 0.3, bound=True)
    time.sleep(0.3)                   # heartbeat lines of the fit
    phases.update("report", "the initial panel (1 of 2): 1/2 tiles", 0.25)
    time.sleep(0.3)
    phases.update("fit", "4 evaluations (budget 10), objective 0.4", 0.4, bound=True)
    time.sleep(0.3)
    phases.close()
    labels = [line.split(": ")[1] for line in log.getvalue().splitlines()]
    assert labels[0] == "fit" and "report" in labels, labels
    # Each phase's lines together, in the order the phases came.
    assert [l for i, l in enumerate(labels) if i == 0 or labels[i - 1] != l] == ["fit", "report", "fit"], labels
    elapsed = [float(m) for m in re.findall(r"([\d.]+) s elapsed", log.getvalue())]
    back = labels.index("fit", labels.index("report"))
    assert elapsed[0] >= 0.15, log.getvalue()             # the fit's time from the Phases' start
    assert elapsed[back] >= 0.75, log.getvalue()          # from the fit's first start, not its return
    quiet = io.StringIO()
    Phases(quiet=True, stream=quiet, every=0.0).update("report", "x")
    assert quiet.getvalue() == ""


def test_the_report_has_its_own_progress_lines_after_the_fit_s(capsys, tmp_path, monkeypatch):
    """Off a terminal, with a line at every update (LOG_EVERY 0): the fit's lines, then the report's:
    each panel's quadrature choice and its tiles, in order, then the writing of its files; no fit line
    after the first report line."""
    from usdfog import progress
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage, fog=False)
    monkeypatch.setattr(progress, "LOG_EVERY", 0.0)
    code, out, err = run(capsys, "fit", stage, "--steps", 48, "--report", tmp_path / "report")
    assert code == 0, err
    lines = [l for l in err.splitlines() if re.match(r"usdfog: (fit|report): ", l)]
    first = next(i for i, l in enumerate(lines) if l.startswith("usdfog: report: "))
    assert first > 0 and all(l.startswith("usdfog: fit: ") for l in lines[:first]), err
    report = lines[first:]
    assert all(l.startswith("usdfog: report: ") for l in report), err
    texts = [re.sub(r"(, \d+%)?, [\d.]+ s elapsed(, about \d+ s left)?$", "", l[len("usdfog: report: "):])
             for l in report]
    for panel, number in (("initial", 1), ("fitted", 2)):
        where = f"the {panel} panel ({number} of 2)"
        mine = [t for t in texts if t.startswith(where)]
        assert mine[0] == f"{where}: choosing the quadrature", texts
        tiles = [re.fullmatch(re.escape(where) + r": (\d+)/(\d+) tiles", t).groups() for t in mine[1:]]
        assert tiles and [int(d) for d, _ in tiles] == list(range(1, int(tiles[0][1]) + 1)), texts
    assert texts[-1] == "writing the contact sheet and the convergence curve", texts
    assert all(re.fullmatch(PANEL + r": (choosing the quadrature|\d+/\d+ tiles)", t) for t in texts[:-1]), texts
    assert (tmp_path / "report/contact_sheet.png").is_file() and (tmp_path / "report/convergence.png").is_file()
