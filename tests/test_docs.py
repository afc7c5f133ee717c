"""The README's and the docs' examples, run as written against the real service on a loopback
port (only the service's address is replaced), and what the front page says about the
repository: its setup commands, its links, every command's ``--help``.

Shell examples run in a scratch directory where ``tests/`` and ``examples/`` are the
repository's, so the files they write (``/tmp/segment.json`` aside) land there, as they would in
a fresh clone, which has no ``data/``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests" / "ops"))

from ops_live import free_port, running_server, service_env  # noqa: E402

from service.cli import COMMANDS, HelpFormatter, build_parser  # noqa: E402

README = REPO / "README.md"
ADDRESS = "http://localhost:8000"  # where the docs' service runs
SAMPLE = "S=tests/data/sample\n"  # docs/api.md defines it once for all its examples
PLACEHOLDER = re.compile(r"<[a-z][^>]*>")  # `<pid of mmrnet serve>`: a template, not a command
ERROR_JSON = re.compile(r'"error":\s*\{')


def blocks(path: Path, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", path.read_text(), re.M | re.S)


def commands(block: str) -> list[str]:
    """The block's commands: continuation lines joined, comments and blank lines dropped."""
    joined = re.sub(r"\\\n\s*", " ", block)
    return [c for line in joined.splitlines() if (c := line.strip()) and not c.startswith("#")]


def runnable(block: str) -> bool:
    """curl and variables only: Docker, signals and installs are tested elsewhere."""
    cmds = commands(block)
    return (
        ADDRESS in block
        and not PLACEHOLDER.search(block)
        and all(c.startswith("curl ") or re.match(r"^[A-Z]+=", c) for c in cmds)
    )


DOC_EXAMPLES = [
    pytest.param(doc, k, block, id=f"{doc}-{k}")
    for doc in ("docs/api.md", "docs/operations.md")
    for k, block in enumerate(blocks(REPO / doc, "(?:bash|sh)"))
    if runnable(block)
]


@pytest.fixture(scope="module")
def service(model_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``mmrnet serve`` with the default settings, as ``./scripts/serve.sh`` runs it."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "service.cli", "serve", "--model", str(model_path)]
    command += ["--host", "127.0.0.1", "--port", str(port)]
    log = tmp_path_factory.mktemp("docs") / "service.log"
    with running_server("service", command, f"{url}/readyz", log, 180, REPO, service_env()):
        yield url


@pytest.fixture(scope="module")
def clone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    where = tmp_path_factory.mktemp("clone")
    for name in ("tests", "examples"):
        (where / name).symlink_to(REPO / name)
    return where


def run(args: list[str], cwd: Path, stdin: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run(
        args, cwd=cwd, input=stdin, capture_output=True, text=True, timeout=120, env=env
    )


def shell(block: str, service: str, cwd: Path) -> subprocess.CompletedProcess:
    r = run(["bash", "-eo", "pipefail", "-c", block.replace(ADDRESS, service)], cwd)
    assert r.returncode == 0, f"{block}\n{r.stderr}"
    assert not ERROR_JSON.search(r.stdout), r.stdout[:2000]
    return r


# --- the README ----------------------------------------------------------------------------


def test_the_readme_starts_with_the_two_setup_commands() -> None:
    first = commands(blocks(README, "bash")[0])
    assert [c.split("#")[0].strip() for c in first] == ["./scripts/serve.sh", "./scripts/test.sh"]
    assert all(os.access(REPO / c.split()[0], os.X_OK) for c in first)
    assert README.read_text().startswith("# MMRNet service\n\n```bash\n./scripts/serve.sh")
    # The client example runs in .venv: the test set-up installs the client there.
    assert "-e ./client" in (REPO / "scripts" / "test.sh").read_text()


def test_the_readmes_links_stay_inside_the_clone() -> None:
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README.read_text())
    assert links and all((REPO / link).is_file() for link in links if "://" not in link)
    assert "../" not in README.read_text()


def test_the_readmes_curl_answers_the_sample_scene_with_a_pick_order(service, clone) -> None:
    [block] = [b for b in blocks(README, "bash") if ADDRESS in b]
    shell(block, service, clone)
    r = json.loads(Path("/tmp/segment.json").read_text())
    assert r["mode"] == "fused" and r["geometry_unavailable"] is None
    assert r["pick_order"] and len(r["objects"]) >= 5
    first = r["objects"][r["pick_order"][0]]
    assert first["pick_safe"] and first["geometry"]["pick"]["point_m"]


def test_the_readmes_python_example_runs_in_the_projects_venv(service, clone) -> None:
    probe = run([sys.executable, "-c", "import mmrnet_client"], clone)
    if probe.returncode:
        pytest.skip("the client is not installed here: pip install -e ./client (test.sh does)")
    [code] = blocks(README, "python")
    r = run([sys.executable, "-c", code.replace(ADDRESS, service)], clone)
    assert r.returncode == 0, r.stderr
    assert re.match(r"fused \d+ objects, pick order \[\d+(, \d+)*\]\n", r.stdout), r.stdout
    assert re.search(r"^first pick at \[.*\] m, camera frame$", r.stdout, re.M), r.stdout


# --- the docs ------------------------------------------------------------------------------


@pytest.mark.parametrize(("doc", "k", "block"), DOC_EXAMPLES)
def test_the_docs_curl_examples_run_as_written(service, clone, doc, k, block) -> None:
    shell(SAMPLE + block if doc == "docs/api.md" else block, service, clone)
    for png in re.findall(r"-o (\S+\.png)", block):
        assert (clone / png).read_bytes().startswith(b"\x89PNG"), png


def test_the_pick_loop_examples(service, clone) -> None:
    doc = (REPO / "examples" / "pick_loop.py").read_text()
    sample, sim = re.findall(r"^ +(python examples/pick_loop\.py.*?)(?:  +#.*)?$", doc, re.M)
    r = run([sys.executable, *sample.split()[1:], "--url", service], clone)
    assert r.returncode == 0 and "pick object" in r.stdout, r.stdout + r.stderr
    # A fresh clone has no data/: a usage error that says how to make it, not a traceback.
    r = run([sys.executable, *sim.replace("http://127.0.0.1:8000", service).split()[1:]], clone)
    assert r.returncode == 2 and "mmrnet sim --out data/test-3d" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_every_commands_help_explains_every_option() -> None:
    """docs/training.md: each command's ``--help`` explains every option; ``HelpFormatter``
    adds each default its help does not state."""
    parser = build_parser()
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) == set(COMMANDS)
    missing = []
    for name, command in sub.choices.items():
        assert command.formatter_class is HelpFormatter
        command.format_help()  # every help string renders (a bad %-format raises)
        missing += [
            f"{name} {'/'.join(a.option_strings) or a.dest}"
            for a in command._actions
            if not a.help or a.help == argparse.SUPPRESS
        ]
    assert missing == []
