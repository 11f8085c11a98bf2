"""The README's commands run as printed: every command line of its code blocks is either run here (the cheap
ones, in a scratch folder holding the files they name) or skipped with a reason listed in SKIPPED; a command that
is neither fails the test, so a new README command has to be classified. Synopsis lines (``[--option]``,
``A|B`` placeholders) are checked against the command's ``--help``: the command and every option it names exist.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.conftest import REPO

README = REPO / "README.md"
PREFIXES = ("hybridpoint ", ".venv/bin/hybridpoint ", "python ", "make ", "torchrun ", "pip ")
# regex on the command line -> why it is not run here
SKIPPED = {
    r"^make (demo|test)": "creates a virtual environment and installs the package (minutes, network)",
    r"^pip install": "installs packages (network)",
    r"^(\.venv/bin/)?hybridpoint register ": "a full registration of a sample pair or of the user's own files",
    r"^hybridpoint register-many ": "needs official fragments and a GeoTransformer checkpoint",
    r"^hybridpoint train ": "training (minutes to days) on data that is not bundled",
    r"^torchrun ": "distributed training on data that is not bundled",
    r"^hybridpoint evaluate --benchmark": "needs the 3DMatch / KITTI benchmark data and a trained checkpoint",
    r"^python scripts/(train_shipped|ship_weights)\.py": "trains / installs the shipped models (about an hour)",
    r"^python benchmarks/": "benchmarks on the shared real data (minutes)",
}
RUN = (r"^hybridpoint inspect samples/", r"^hybridpoint evaluate-logs ", r"^hybridpoint info$")


def code_blocks(text: str) -> list[tuple[str, str]]:
    """(language, body) of every fenced block."""
    return re.findall(r"^```(\w*)\n(.*?)^```", text, flags=re.S | re.M)


def commands(body: str) -> list[tuple[str, str | None]]:
    """Command lines of a shell block (``$`` prompts and comments stripped, ``\\`` continuations joined), each with
    the line printed after it when the block shows a session (the command's expected output), else None."""
    lines = body.splitlines()
    out: list[tuple[str, str | None]] = []
    k = 0
    while k < len(lines):
        line = lines[k].strip()
        while line.endswith("\\") and k + 1 < len(lines):
            k += 1
            line = line[:-1].rstrip() + " " + lines[k].strip()
        prompt = line.startswith("$ ")
        line = line[2:] if prompt else line
        k += 1
        if line.startswith(PREFIXES):
            line = re.sub(r"\s+#\s.*$", "", line).strip()
            following = lines[k].strip() if prompt and k < len(lines) and not lines[k].startswith("$") else None
            out.append((line, following))
    return out


def readme_commands() -> list[tuple[str, str | None]]:
    return [c for lang, body in code_blocks(README.read_text(encoding="utf-8")) if lang in ("", "bash")
            for c in commands(body)]


def is_synopsis(command: str) -> bool:
    return "[" in command or bool(re.search(r"\b[A-Z]{2,}\b", command.split(" ", 2)[-1])) and "|" in command


def run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "250", "TERM": "dumb", "NO_COLOR": "1"}
    return subprocess.run([sys.executable, "-m", "hybridpoint.cli", *args], cwd=cwd, capture_output=True,
                          text=True, env=env, timeout=600)


def test_every_readme_command_is_run_or_skipped_with_a_reason():
    found = readme_commands()
    assert len(found) > 20, "the extraction found too few commands"
    unclassified = [c for c, _ in found if not is_synopsis(c) and not any(re.search(p, c) for p in RUN)
                    and not any(re.search(p, c) for p in SKIPPED)]
    assert unclassified == [], f"classify these README commands (run them here or add a skip reason): {unclassified}"
    assert any(re.search(p, c) for c, _ in found for p in RUN[:2]), "the cheap commands are gone from the README"


def test_synopsis_lines_name_real_commands_and_options():
    synopses = [c for c, _ in readme_commands() if is_synopsis(c) and c.startswith("hybridpoint ")]
    assert len(synopses) >= 6
    helps: dict[str, str] = {}
    for line in synopses:
        name = line.split()[1]
        if name not in helps:
            result = run([name, "--help"], REPO)
            assert result.returncode == 0, f"{line}: 'hybridpoint {name} --help' fails: {result.stderr[-500:]}"
            helps[name] = result.stdout
        for option in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*|-[a-zA-Z])\b", line):
            assert option in helps[name], f"README synopsis '{line}': {name} has no option {option}"


def _gt_fixture(root: Path) -> None:
    """A one-scene benchmark folder (3 counted pairs) and estimates for 2 of them, one 0.3 m off."""
    from hybridpoint.evaluation.logs import LogEntry, write_log

    scene = root / "3DMatch" / "metadata" / "benchmarks" / "3DMatch" / "kitchen"
    pairs = [(0, 2), (0, 3), (1, 4)]
    write_log(scene / "gt.log", [LogEntry(i, j, 5, np.eye(4)) for i, j in pairs])
    info = "\n".join(" ".join(str(1000.0 * (r == c)) for c in range(6)) for r in range(6))
    (scene / "gt.info").write_text("".join(f"{i} {j} 5\n{info}\n" for i, j in pairs))
    off = np.eye(4)
    off[:3, 3] = [0.3, 0.0, 0.0]
    write_log(root / "results" / "3DMatch" / "kitchen" / "est.log", [LogEntry(0, 2, 5, np.eye(4)),
                                                                      LogEntry(0, 3, 5, off)])


def test_cheap_commands_run_as_printed(tmp_path):
    (tmp_path / "samples").symlink_to(REPO / "samples")
    _gt_fixture(tmp_path)
    ran = 0
    for command, expected in readme_commands():
        if is_synopsis(command) or not any(re.search(p, command) for p in RUN):
            continue
        result = run(command.split()[1:], tmp_path)
        assert result.returncode == 0, f"README command failed: {command}\n{result.stderr[-1000:]}"
        if expected is not None and not expected.startswith(("{", "...")):
            assert result.stdout.strip().splitlines()[-1] == expected, command
        ran += 1
        if command.startswith("hybridpoint inspect"):
            assert (tmp_path / "nodes.ply").is_file() and (tmp_path / "nodes.png").is_file()
        if command.startswith("hybridpoint evaluate-logs") and "--json" in command:
            import json

            summary = json.loads(result.stdout)
            assert summary["pairs"] == 3 and summary["successes"] == 1 and summary["missing"] == 1
            assert "1 of 3 counted pairs have no estimate" in result.stderr
    assert ran >= 3


def test_python_api_snippet_runs(tmp_path):
    """The first Python block of the README, on the bundled room pair copied to src.ply / ref.ply."""
    snippet = next(body for lang, body in code_blocks(README.read_text(encoding="utf-8")) if lang == "python")
    for name in ("src", "ref"):
        (tmp_path / f"{name}.ply").symlink_to(REPO / "samples" / f"room_{name}.ply")
    check = "\nimport numpy as np\nassert np.asarray(result.transform).shape == (4, 4)\nprint('snippet ok')\n"
    result = subprocess.run([sys.executable, "-c", snippet + check], cwd=tmp_path, capture_output=True, text=True,
                            timeout=900)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "snippet ok" in result.stdout
