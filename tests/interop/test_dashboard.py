"""The live dashboard in a real browser: Debian's headless Chromium driven by
Playwright, against `e3pose serve` with the default model fed by
`e3pose-sim scan`. The page must render (canvases drawn, no console errors),
update while navigators arrive, and show the navigator index the client
sent; a second dashboard that comes and goes mid-scan, and a subscriber
that never reads, must not disturb the replies."""
import json
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

from conftest import ROOT, _binary, _free_port

SLICES = 12
CHROMIUM = os.environ.get("E3POSE_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
CANVASES = ["view-axial", "view-coronal", "view-sagittal", "chart-rotation", "chart-latency"]


@pytest.fixture
def default_server(tmp_path):
    model = ROOT / "models" / "default"
    assert (model / "manifest.json").exists(), f"the shipped default model is missing: {model}"
    grpc_port, http_port = _free_port(), _free_port()
    proc = subprocess.Popen(
        [str(_binary()), "serve", "--model", str(model), "--backend", "cpu",
         "--grpc-listen", f"127.0.0.1:{grpc_port}", "--http-listen", f"127.0.0.1:{http_port}",
         "--record-dir", str(tmp_path / "recordings"), "--workers", "1"],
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
    yield f"127.0.0.1:{grpc_port}", f"http://127.0.0.1:{http_port}"
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)


def _sim() -> Path:
    sim = _binary().parent / "e3pose-sim"
    assert sim.exists(), "e3pose-sim not built: run cargo build -p e3pose-client-sim first"
    return sim


def _launch(pw):
    assert CHROMIUM, "Chromium not found: apt-get install chromium (or set E3POSE_CHROMIUM)"
    # The system browser: CI has no network for Playwright's own download.
    return pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])


def _watch(page, errors):
    page.on("console", lambda m: errors.append(f"console: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))


def _distinct_colours(page, canvas_id) -> int:
    return page.evaluate(
        """(id) => {
            const c = document.getElementById(id);
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            const seen = new Set();
            for (let i = 0; i < d.length; i += 4) seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
            return seen.size;
        }""",
        canvas_id,
    )


def test_dashboard_follows_a_live_scan(default_server, tmp_path):
    from playwright.sync_api import sync_playwright

    addr, base = default_server
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = _launch(pw)
        page = browser.new_page(viewport={"width": 1360, "height": 900})
        _watch(page, errors)
        response = page.goto(base + "/dashboard")
        assert "default-src 'none'" in response.headers["content-security-policy"]
        # Predicates as functions: the page's CSP forbids evaluating strings.
        page.wait_for_function("() => document.getElementById('connection').textContent === 'live'")
        assert page.text_content("#slice-index") == "–"
        # Every value the index shows, in order.
        page.evaluate(
            """() => {
                window.seen = [];
                const el = document.getElementById('slice-index');
                new MutationObserver(() => window.seen.push(el.textContent))
                    .observe(el, { childList: true, characterData: true, subtree: true });
            }"""
        )

        scan_out = tmp_path / "scan"
        scan = subprocess.Popen(
            [str(_sim()), "scan", "--server", addr, "--slices", str(SLICES), "--fast",
             "--seed", "3", "--out", str(scan_out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            # Live: the page shows navigators while the scan is still going.
            page.wait_for_function(
                "() => Number(document.getElementById('slice-index').textContent) >= 2", timeout=600_000)
            mid_scan = page.text_content("#slice-index")

            # A second dashboard joins mid-scan (with a token in the fragment:
            # it must go out as a header on every request, never in a URL),
            # and a subscriber that never reads its stream.
            stalled = socket.create_connection(("127.0.0.1", int(base.rsplit(":", 1)[1])))
            stalled.sendall(b"GET /dashboard/events HTTP/1.1\r\nHost: x\r\n\r\n")
            second = browser.new_page()
            _watch(second, errors)
            sent = []
            second.on("request", lambda r: sent.append((r.url, r.headers.get("authorization"))))
            second.goto(base + "/dashboard#token=secret-abc")
            second.wait_for_function(
                "() => /^[0-9]+$/.test(document.getElementById('slice-index').textContent)", timeout=600_000)
            second.close()

            out, err = scan.communicate(timeout=900)
        finally:
            if scan.poll() is None:
                scan.kill()
        assert scan.returncode == 0, err + out

        # The replies were undisturbed: one per navigator, in order, each answered.
        study = json.loads((scan_out / "scan.json").read_text())
        stack = study["stacks"][0]
        sent_indices = [s["index"] for s in stack["slices"]]
        assert sent_indices == list(range(SLICES))
        assert stack["extra_replies"] == 0
        statuses = [s["status"] for s in stack["slices"]]
        for s in stack["slices"]:
            assert s["status"] in ("OK", "LOW_CONFIDENCE", "FALLBACK"), statuses
            assert s["latency_ms"] > 0
        # ERROR is a reply with no pose at all (no estimate and no confirmed
        # pose yet, an undecodable or out-of-plan navigator, an unknown
        # session, a stopped worker): a working server never sends it on these
        # well-formed navigators. This test wrote docs/dashboard.png
        # (preview-4, this scan: seed 3, GA 30), whose counts read 12 of 12
        # OK; the demo (docs/repartition/demo-after.txt) gives 12 of 12, and
        # each of the six coverage soaks (docs/soak/coverage-on-off-2026-12-25/)
        # 120 of 120. At least half OK leaves room for a flagged estimate or
        # two and still fails a server whose estimates are wrong (jumps:
        # LOW_CONFIDENCE; misses: FALLBACK).
        assert statuses.count("OK") >= SLICES // 2, statuses

        # The page ends on the last navigator the client sent, views included.
        last = str(sent_indices[-1])
        page.wait_for_function(
            f"() => document.getElementById('slice-index').textContent === '{last}' && "
            f"document.getElementById('views-index').textContent === '{last}'", timeout=120_000)
        assert page.text_content("#session-id") == stack["session_id"]
        seen = [int(v) for v in page.evaluate("window.seen") if v.isdigit()]
        assert seen == sorted(set(seen)), f"the index went backwards or repeated: {seen}"
        assert int(mid_scan) < SLICES - 1 and seen[-1] == SLICES - 1, seen

        # Status counts match what the client received.
        counts = page.evaluate(
            """() => Object.fromEntries([...document.querySelectorAll('#status-counts .count')]
                   .map((b) => [b.dataset.status, Number(b.querySelector('b').textContent)]))"""
        )
        expected = {k: 0 for k in ("OK", "LOW_CONFIDENCE", "FALLBACK", "ERROR", "INVALID_INPUT")}
        for s in stack["slices"]:
            expected[s["status"]] += 1
        assert counts == expected
        # Where the latest pose came from, in words (not the wire enum's name).
        assert page.text_content("#latest-source") in {"estimate", "confirmed", "tracked", "predicted"}

        # Every canvas has been drawn on (a blank one is a single colour).
        for c in CANVASES:
            assert _distinct_colours(page, c) > 8, f"{c} looks blank"

        # The coverage panel follows the server's coverage of this session:
        # with a trusted brain it shows a map and a list (or says there is
        # nothing to re-acquire); without one it says so.
        with urllib.request.urlopen(f"{base}/dashboard/api/session/{stack['session_id']}") as r:
            coverage = json.load(r)["coverage"]
        if coverage is not None and coverage["view"] is not None:
            page.wait_for_function(
                f"() => document.getElementById('coverage-index').textContent === '{coverage['index']}'",
                timeout=120_000)
            assert "uncovered" in page.text_content("#coverage-gap")
            assert _distinct_colours(page, "coverage-map") > 2, "the coverage map looks blank"
            items = page.eval_on_selector_all("#coverage-list li", "els => els.map((e) => e.textContent)")
            assert items and all(t.startswith("slice ") or t == "nothing to re-acquire" for t in items), items
        else:
            assert page.text_content("#coverage-gap") == "no trusted brain yet"

        # The server's own trace holds the same indices.
        with urllib.request.urlopen(f"{base}/dashboard/api/session/{stack['session_id']}") as r:
            trace = json.load(r)["trace"]
        assert [p["index"] for p in trace["points"]] == sent_indices

        shot = tmp_path / "dashboard.png"
        page.screenshot(path=str(shot), full_page=True)
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        if os.environ.get("E3POSE_DASHBOARD_PNG"):
            shutil.copy(shot, os.environ["E3POSE_DASHBOARD_PNG"])
        browser.close()
        stalled.close()

    assert errors == []
    ours = [(u, a) for u, a in sent if "/dashboard/api/" in u or u.endswith("/dashboard/events")]
    assert any(u.endswith("/dashboard/events") for u, _ in ours), ours
    assert ours and all(a == "Bearer secret-abc" for _, a in ours), ours
    assert all("secret-abc" not in u for u, _ in sent), sent
