"""The figures too slow for a documentation build, run once and stored as ``docs/figures/<name>.json``.

Each stored file holds the exact command, the UTC date it ran, the duav version, and the command's own ``--json``
output. The pages render their tables from these files (``duav-table`` with ``:stored:``), and
``tests/unit/test_docs.py`` checks that every figure a page shows is the stored output's. Refresh one (or all)::

    python3 docs/_ext/stored_figures.py [NAME ...]
"""

from __future__ import annotations

import datetime
import json
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path

FIGURES = Path(__file__).resolve().parents[1] / "figures"
ROOT = FIGURES.parents[1]

_ROBUSTNESS = [
    "robustness",
    "--law",
    "tde-ismc-smooth,smc-smooth,tde-ismc,smc",
    "--plant",
    "realistic",
    "--reference",
    "c",
    "--draws",
    "200",
    "--spread",
    "0.5",
    "--json",
]
_PREVIEW_ROBUSTNESS = [
    "robustness",
    "--law",
    "tde-preview",
    "--reference-source",
    "generated",
    "--plant",
    "realistic",
    "--reference",
    "c",
    "--draws",
    "200",
    "--spread",
    "0.5",
    "--json",
]
# docs/flight.md: tde-preview on streamed setpoints (the flight case)
_FLIGHT_ROBUSTNESS = [*_PREVIEW_ROBUSTNESS[:2], "tde-preview,tde-ismc-smooth", "--reference-source", "setpoint"]
_FLIGHT_ROBUSTNESS += _PREVIEW_ROBUSTNESS[5:]
_FLIGHT_HIL = ["hil", "--interface", "virtual", "--lockstep", "--plant", "realistic", "--law", "tde-preview"]
_FLIGHT_HIL += ["--reference-source", "setpoint"]
_FLIGHT_FAULTS = {"delay": "delay=3", "noise": "noise=0:20:0.1"}
_SYSID = "chirp:amplitude_deg=5,f_start_hz=0.05,f_end_hz=5,duration_s=20,start_s=1"

#: name -> the duav command lines (the last one's --json is stored; a {log} in an argument is a scratch file)
COMMANDS: dict[str, list[list[str]]] = {
    **{f"robustness-seed{s}": [[*_ROBUSTNESS, "--seed", str(s)]] for s in range(5)},
    **{f"preview-robustness-seed{s}": [[*_PREVIEW_ROBUSTNESS, "--seed", str(s)]] for s in range(5)},
    # the acceptance campaign: the nominal plant and 50 drawn ones
    "identify-montecarlo": [["identify", "--monte-carlo", "50", "--seed", "0", "--json"]],
    "identify-lockstep": [
        [
            "hil",
            "--interface",
            "virtual",
            "--lockstep",
            "--plant",
            "realistic",
            "--law",
            "tde-ismc-smooth",
            "--reference",
            "c",
            "--duration",
            "22",
            "--sysid",
            _SYSID,
            "--log",
            "{log}",
        ],
        ["identify", "{log}", "--json"],
    ],
    **{f"flight-robustness-seed{s}": [[*_FLIGHT_ROBUSTNESS, "--seed", str(s)]] for s in range(5)},
    **{
        f"flight-hil-{name}-{ref}": [[*_FLIGHT_HIL, "--reference", ref, "--fault", fault, "--json"]]
        for name, fault in _FLIGHT_FAULTS.items()
        for ref in "abcd"
    },
    "flight-bound": [
        [
            *["bound", "--plant", "realistic", "--law", "tde-preview,tde-ismc-smooth,tde-ismc"],
            *["--reference-source", "setpoint", "--json"],
        ]
    ],
    "bound": [["bound", "--plant", "realistic", "--law", "tde-preview,tde-ismc-smooth,tde-ismc", "--json"]],
    "bench": [["bench", "--ticks", "20000", "--realtime-s", "30", "--json"]],
    "bench-crossover": [["bench", "--crossover", "--json"]],
}


def command_text(name: str) -> str:
    """The commands as a user types them (``run.log`` for the scratch file)."""
    return "\n".join("duav " + " ".join(a.replace("{log}", "run.log") for a in argv) for argv in COMMANDS[name])


def load(name: str) -> dict:
    return json.loads((FIGURES / f"{name}.json").read_text())


def refresh(name: str) -> Path:
    with tempfile.TemporaryDirectory() as tmp:
        log = str(Path(tmp) / "run.log")
        out = ""
        for argv in COMMANDS[name]:
            argv = [a.replace("{log}", log) for a in argv]
            print(f"[stored_figures] {name}: duav {' '.join(argv)}", file=sys.stderr, flush=True)
            done = subprocess.run(
                [sys.executable, "-m", "duav", *argv], cwd=ROOT, check=True, stdout=subprocess.PIPE, text=True
            )
            out = done.stdout
    doc = {
        "name": name,
        "command": command_text(name),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "duav_version": metadata.version("duav"),
        "output": json.loads(out),
    }
    path = FIGURES / f"{name}.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


if __name__ == "__main__":
    for n in sys.argv[1:] or list(COMMANDS):
        print(f"wrote {refresh(n)}", file=sys.stderr)
