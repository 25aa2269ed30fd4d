"""End to end: `e3pose serve` with the default model, `e3pose-sim scan` for a
short closed-loop stack against it, the session's MCAP read back with the
Python mcap reader (every exchange there), and `e3pose replay` of it, offline
and against the live server, to identical prescriptions."""
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT, _binary, _free_port

SLICES = 5


def _sim_binary() -> Path:
    sim = _binary().parent / "e3pose-sim"
    if not sim.exists():
        raise RuntimeError("e3pose-sim not built: run cargo build -p e3pose-client-sim first")
    return sim


def _model(_tmp: Path) -> Path:
    default = ROOT / "models" / "default"
    if not (default / "manifest.json").exists():
        raise RuntimeError(f"the shipped default model is missing: {default}/manifest.json")
    return default


@pytest.fixture
def live(tmp_path):
    model = _model(tmp_path)
    grpc_port, http_port = _free_port(), _free_port()
    record_dir = tmp_path / "recordings"
    proc = subprocess.Popen(
        [str(_binary()), "serve", "--model", str(model), "--backend", "cpu",
         "--grpc-listen", f"127.0.0.1:{grpc_port}", "--http-listen", f"127.0.0.1:{http_port}",
         "--record-dir", str(record_dir), "--workers", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    deadline = time.time() + 120
    while True:
        if proc.poll() is not None:
            raise RuntimeError("server exited: " + proc.stderr.read().decode())
        try:
            socket.create_connection(("127.0.0.1", grpc_port), timeout=0.5).close()
            break
        except OSError:
            if time.time() > deadline:
                proc.kill()
                raise RuntimeError("server did not start listening within 120 s")
            time.sleep(0.2)
    yield model, f"127.0.0.1:{grpc_port}"
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)


def _read_mcap(path: Path, stubs):
    from mcap.reader import make_reader

    pb, _ = stubs
    types = {"/session": pb.SessionStarted, "/navigator": pb.Navigator,
             "/prescription": pb.Prescription, "/error": pb.RecordedError,
             "/session_end": pb.SessionEnded}
    out = []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.topic in types:
                msg = types[channel.topic]()
                msg.ParseFromString(message.data)
                out.append((channel.topic, msg))
    return out


def test_closed_loop_scan_is_recorded_and_replays_identically(live, tmp_path, stubs):
    model, addr = live
    scan_out = tmp_path / "scan"
    run = subprocess.run(
        [str(_sim_binary()), "scan", "--server", addr, "--slices", str(SLICES), "--fast",
         "--seed", "3", "--out", str(scan_out)],
        capture_output=True, text=True, timeout=600,
    )
    assert run.returncode == 0, run.stderr + run.stdout
    assert "motion-blind" in run.stdout
    study = json.loads((scan_out / "scan.json").read_text())
    stack = study["stacks"][0]
    assert [s["index"] for s in stack["slices"]] == list(range(SLICES))
    assert stack["extra_replies"] == 0
    statuses = [s["status"] for s in stack["slices"]]
    for s in stack["slices"]:
        assert s["status"] in ("OK", "LOW_CONFIDENCE", "FALLBACK"), statuses
        assert s["latency_ms"] > 0
        # A prescription is scored; a slice without one is not.
        assert (s["prescription"] is None) == (s["obliqueness_deg"] is None)
    # ERROR is a reply with no pose at all (no estimate and no confirmed pose
    # yet, an undecodable or out-of-plan navigator, an unknown session, a
    # stopped worker): a working server never sends it on these well-formed
    # navigators. test_dashboard.py scans the same phantom (seed 3, GA 30)
    # for 12 slices, and the screenshot it wrote (docs/dashboard.png,
    # preview-4) counts 12 of 12 OK; the demo (docs/repartition/demo-after.txt)
    # gives 12 of 12, and each of the six coverage soaks
    # (docs/soak/coverage-on-off-2026-12-25/) 120 of 120. At least half OK
    # leaves room for a flagged estimate or two and still fails a server whose
    # estimates are wrong (jumps: LOW_CONFIDENCE; misses: FALLBACK).
    assert statuses.count("OK") >= (SLICES + 1) // 2, statuses
    assert (scan_out / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # The recording, read by an independent MCAP reader, holds every exchange.
    recording = Path(stack["recording"])
    messages = _read_mcap(recording, stubs)
    topics = [t for t, _ in messages]
    assert topics[0] == "/session" and topics[-1] == "/session_end"
    navs = [m for t, m in messages if t == "/navigator"]
    answers = [(t, m) for t, m in messages if t in ("/prescription", "/error")]
    assert [n.index for n in navs] == list(range(SLICES))
    assert [m.index for _, m in answers] == list(range(SLICES))
    assert all(n.session_id == stack["session_id"] for n in navs)
    pb, _ = stubs
    recorded_status = [pb.Status.Name(m.status).removeprefix("STATUS_") for t, m in answers]
    assert recorded_status == [s["status"] for s in stack["slices"]]
    end = messages[-1][1]
    assert (end.navigators, end.prescriptions) == (SLICES, SLICES)

    # Offline replay through the same pipeline gives the same prescriptions.
    report = tmp_path / "replay.json"
    rep = subprocess.run(
        [str(_binary()), "replay", str(recording), "--model", str(model), "--backend", "cpu",
         "--max-rot-deg", "1e-6", "--max-trans-mm", "1e-6", "--json", str(report)],
        capture_output=True, text=True, timeout=600,
    )
    assert rep.returncode == 0, rep.stderr + rep.stdout
    r = json.loads(report.read_text())
    assert (r["navigators"], r["compared"], r["identical"], r["failed"]) == (SLICES, SLICES, SLICES, 0), rep.stdout

    # And so does the live server, in a new session.
    live_report = tmp_path / "replay-live.json"
    rep = subprocess.run(
        [str(_binary().parent / "e3pose-lab"), "replay", str(recording), "--against", addr,
         "--max-rot-deg", "1e-6", "--max-trans-mm", "1e-6", "--json", str(live_report)],
        capture_output=True, text=True, timeout=600,
    )
    assert rep.returncode == 0, rep.stderr + rep.stdout
    r = json.loads(live_report.read_text())
    assert (r["compared"], r["identical"], r["failed"]) == (SLICES, SLICES, 0), rep.stdout


def test_replay_refuses_a_file_that_is_not_a_recording(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_bytes(b"certainly not MCAP\n" * 10)
    rep = subprocess.run(
        [str(_binary()), "replay", str(bad), "--model", str(tmp_path / "no-model")],
        capture_output=True, text=True, timeout=60,
    )
    assert rep.returncode != 0
    assert "not a readable MCAP recording" in rep.stderr, rep.stderr
    assert "notes.mcap" in rep.stderr
