"""The docs state what is true now: the parameter reference is the code's, every figure sits in a
block that names the command printing it, and no text speaks of the project's history."""
from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

from conftest import load_script

ROOT = Path(__file__).resolve().parents[2]
update_docs = load_script("bench/update_docs.py")
# Written in pieces, so this file does not find itself.
HISTORY = re.compile("|".join(["this " + "stop", "last " + "stop", "stop" + "'s", "issue" + r" #?[0-9]",
                               "previous " + "session", "this " + "session"]), re.IGNORECASE)
TEXT = (".md", ".py", ".yaml", ".msg", ".txt", ".cfg", ".toml", ".ini", ".dbc", ".xml", ".json", ".sh")


def test_the_parameter_reference_is_generated_from_the_tables():
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "parameter_reference.py"), "--check"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_the_readme_is_a_users_page():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 320


def test_every_generated_block_names_a_benchmark_of_the_repo():
    blocks = update_docs.blocks(update_docs.documents())
    assert blocks, "no generated blocks"
    for block in blocks:
        words = shlex.split(block.command)
        assert words[0] == "python", block
        assert (ROOT / words[1]).is_file(), block


def test_no_text_of_the_repo_speaks_of_its_history():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
    found = [f"{name}:{n}: {line.strip()}" for name in tracked if name.endswith(TEXT)
             for n, line in enumerate((ROOT / name).read_text(errors="replace").splitlines(), 1)
             if HISTORY.search(line)]
    assert not found, "\n".join(found)
