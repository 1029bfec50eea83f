"""What every `swarm` command shares (swarm.cli): version, -v anywhere, completion, and one
exit-code rule (2 usage, 1 run-time) with one-line errors. Real processes."""

import os
import subprocess

from support.network import pick_free_udp_port, tcp_endpoint
from support.processes import DEFAULT_TIMEOUT, REPO_ROOT, swarm_command


def swarm(
    *args: str, env: dict[str, str] | None = None, timeout: float = DEFAULT_TIMEOUT
) -> subprocess.CompletedProcess:
    return subprocess.run(
        swarm_command(*args),
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def test_version():
    result = swarm("--version")
    assert result.returncode == 0
    assert result.stdout.startswith("flowswarm ")


def test_verbose_after_the_subcommand_turns_on_debug(free_port, start_process):
    endpoint = tcp_endpoint(free_port)
    router = start_process(swarm_command("router", "-l", endpoint, "-v"), ready=r" DEBUG ")
    router.wait_for_line(r"router \S+ ready")
    assert router.stop() == 0


def test_a_cfg_value_without_quotes_is_a_usage_error_with_the_fix():
    result = swarm("ps", "--cfg", "mode:client")
    assert result.returncode == 2
    assert "strings need quotes (e.g. --cfg 'mode:\"client\"')" in result.stderr
    assert ".rs:" not in result.stderr and "Json5Err" not in result.stderr


def test_a_missing_config_file_is_a_usage_error_for_every_zenoh_command(tmp_path):
    for command in ("ps", "router", "fusion"):
        result = swarm(command, "-c", str(tmp_path / "none.json5"))
        assert result.returncode == 2, (command, result.stderr)
        assert "cannot read zenoh config file" in result.stderr
        assert ".rs:" not in result.stderr


def test_a_bad_mavlink_url_is_a_usage_error_listing_the_accepted_forms(tmp_path):
    result = swarm("mission", "download", "udpin:127.0.0.1:abc", str(tmp_path / "m.plan"))
    assert result.returncode == 2
    assert "bad MAVLink URL 'udpin:127.0.0.1:abc' (the port must be a number" in result.stderr
    assert "use udpin:HOST:PORT, udpout:HOST:PORT" in result.stderr
    assert "invalid literal" not in result.stderr
    boat = swarm("boat", "--id", "1", "--mavlink", "udp:nohost")
    assert boat.returncode == 2
    assert "bad MAVLink URL 'udp:nohost' (expected HOST:PORT after the scheme)" in boat.stderr
    good = f"udpin:127.0.0.1:{pick_free_udp_port()}"
    assert "bad MAVLink URL" not in swarm("mission", "clear", good, "--wait", "0.2").stderr


def test_shell_completion_offers_the_options_of_a_subcommand(tmp_path):
    out = tmp_path / "completions"
    line = "swarm up --dr"
    result = swarm(
        env={
            "_ARGCOMPLETE": "1",
            "COMP_LINE": line,
            "COMP_POINT": str(len(line)),
            "_ARGCOMPLETE_STDOUT_FILENAME": str(out),
        }
    )
    assert result.returncode == 0, result.stderr
    assert out.read_text().split() == ["--dry-run"]


def test_every_help_writes_defaults_one_way():
    """``(default: X)`` in every command's --help, never ``(default X)`` or a bare ``(X)``;
    units as words in the metavars (``--deadline SECONDS``, not ``--deadline S``)."""
    import re

    from swarm import cli
    from swarm.app.commands import COMMANDS

    stated = 0
    for name in COMMANDS:
        parser, _ = cli._command_parser(name)
        for each in (parser, *cli.subparsers(parser)):
            text = " ".join(each.format_help().split())
            assert not re.search(r"\(default [^:]|; default \d", text), each.prog
            assert not re.search(r"\([\d.e-]+\) \(default:", text), each.prog
            assert not re.search(r"--[\w-]+ [SM](?![\w/])", text), each.prog
            stated += "(default: " in text
    assert stated > len(COMMANDS)


def test_swarm_up_on_a_taken_port_says_which_port_to_use(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = tcp_endpoint(taken.getsockname()[1])
        scenario = str(REPO_ROOT / "deploy" / "small.toml")
        out = str(tmp_path / "s.json")
        result = swarm("up", scenario, "--router", endpoint, "--out", out, timeout=60)
    assert result.returncode == 1
    assert f"{endpoint} is already in use" in result.stdout
    assert "pick a free port, e.g. `--router tcp/127.0.0.1:" in result.stdout
    assert "router: exited with code 1" in result.stdout  # the short summary names it
    assert ".rs:" not in result.stdout + result.stderr


def test_an_unforeseen_error_is_one_line_and_the_traceback_comes_with_verbose(
    tmp_path, monkeypatch, capsys
):
    import sys

    import pytest

    from swarm import cli

    (tmp_path / "broken_command.py").write_text(
        "def add_arguments(parser):\n    pass\n\n"
        "def run(args):\n    raise KeyError('no such particle')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(cli.COMMANDS, "broken", ("broken_command", "fails"))
    assert cli.main(["broken"]) == 1
    err = capsys.readouterr().err
    assert err == "swarm broken: failed: KeyError: 'no such particle' (-v shows the traceback)\n"
    with pytest.raises(KeyError):
        cli.main(["broken", "-v"])
    sys.modules.pop("broken_command", None)
