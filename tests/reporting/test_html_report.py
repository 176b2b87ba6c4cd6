"""report.html: what the page holds for a run on disk, and the page of a real run in headless Chromium."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from eve_gym.cli.report import main as report_main
from eve_gym.reporting.html_report import ASSETS_DIR, REPORT_NAME, write_html_report
from eve_gym.runs import RunDirectory, make_record, merge_runs


def _data(page: Path) -> dict:
    text = page.read_text(encoding="utf-8")
    m = re.search(r'<script type="application/json" id="eve-data">(.*?)</script>', text, re.S)
    assert m, "the page has no inlined episode data"
    return json.loads(m.group(1))


def _calls(out: Path, ref) -> dict:
    """The calls payload that report.js would load for ``ref = [file n, key]``."""
    n, key = ref
    text = (out / ASSETS_DIR / "calls" / f"{n}.js").read_text(encoding="utf-8")
    m = re.fullmatch(rf"EVE\.calls\({n},(.*)\);\n", text, re.S)
    assert m, text[:200]
    return json.loads(m.group(1))[key]


def _run(tmp_path: Path, name: str, *, workers: int = 1, episodes: int = 3, arms=("base", "eve")) -> RunDirectory:
    run = RunDirectory(tmp_path / name)
    run.write_manifest({"config": {"tasks": ["T@s"], "arms": [{"name": a} for a in arms], "episodes": episodes,
                                   "workers": workers}, "command": "eve-eval test"})
    return run


def _audit(run: RunDirectory, arm: str, choices: list[int], *, episode_ids: list[int] | None = None) -> None:
    """Real AuditLog lines (with images) for arm `arm` of task "T@s"."""
    from eve_gym.verifiers.audit import AuditLog
    from eve_gym.verifiers.base import VerifierOutput

    log = AuditLog(run.out_dir / "verifier_calls" / f"T_s__{arm}")
    for k, choice in enumerate(choices):
        meta = {"env_idx": 0, "step": None} if episode_ids is None else {"env_idx": 0, "episode_id": episode_ids[k]}
        log.record(VerifierOutput("pivot", np.zeros((4, 2)), choice=choice, choice_label=f"c{choice}",
                                  parse_status="ok", prompt=f"prompt {k % 2}", raw_reply=f"reply {choice}",
                                  image_sent=np.full((8, 8, 3), 40 * k, np.uint8)), meta)


def test_html_report_marks_rescued_and_lost_and_holds_the_paired_table(tmp_path):
    run = _run(tmp_path, "r", episodes=3)
    for arm, oks in (("base", (0, 1, 0)), ("eve", (1, 0, 0))):
        for i, ok in enumerate(oks):
            run.append(make_record(arm=arm, task="T@s", episode_id=i, seed=100 + i, success_once=bool(ok),
                                   failure_label="straightforward_success" if ok else "cant_grasp_failure"))
    page = write_html_report(run.out_dir)
    assert page == run.out_dir / REPORT_NAME
    data = _data(page)
    marks = {r["id"]: r["mark"] for r in data["groups"]["T@s|eve"]["rows"]}
    assert marks == {0: "rescued", 1: "lost", 2: ""}
    assert all(r["mark"] == "" for r in data["groups"]["T@s|base"]["rows"])
    assert [r["seed"] for r in data["groups"]["T@s|eve"]["rows"]] == [100, 101, 102]
    text = page.read_text()
    assert "[0.061, 0.792]" in text  # Wilson 95% of 1/3, from the report's summarize()
    assert "cant_grasp_failure" in text and "3 episodes recorded of 6" not in text
    assert "<svg" not in text  # one steered arm: no cost-benefit figure
    assert "http://" not in text and "https://" not in text  # nothing from a network


def test_html_report_matches_calls_to_episodes_by_order_and_links_images(tmp_path):
    run = _run(tmp_path, "r", episodes=3)
    for i, n in enumerate((2, 0, 3)):
        run.append(make_record(arm="base", task="T@s", episode_id=i, seed=i))
        run.append(make_record(arm="eve", task="T@s", episode_id=i, seed=i, verifier_calls=n, interventions=n))
    _audit(run, "eve", [0, 1, 2, 3, 4])
    (run.out_dir / "videos").mkdir()
    (run.out_dir / "videos" / "T_s__eve__ep2.mp4").write_bytes(b"\0")
    data = _data(write_html_report(run.out_dir))
    rows = {r["id"]: r for r in data["groups"]["T@s|eve"]["rows"]}
    assert rows[1]["cf"] is None and rows[0]["ncf"] == 2 and rows[2]["ncf"] == 3
    assert rows[2]["video"] == "videos/T_s__eve__ep2.mp4" and rows[0]["video"] is None
    ep0, ep2 = _calls(run.out_dir, rows[0]["cf"]), _calls(run.out_dir, rows[2]["cf"])
    assert [c["choice"] for c in ep0["calls"]] == [0, 1] and [c["choice"] for c in ep2["calls"]] == [2, 3, 4]
    assert ep2["prompts"] == ["prompt 0", "prompt 1"] and [c["prompt"] for c in ep2["calls"]] == [0, 1, 0]
    image = ep2["calls"][0]["image"]
    assert image == f"verifier_calls/T_s__eve/verifier_images/000002_p{os.getpid()}_pivot.png"
    assert (run.out_dir / image).is_file()
    assert data["loose"] == []
    assert rows[0]["cf"][0] == rows[2]["cf"][0] == 0  # small payloads share one file


def test_html_report_splits_calls_into_files_of_bounded_size(tmp_path, monkeypatch):
    import eve_gym.reporting.html_report as hr

    monkeypatch.setattr(hr, "CHUNK_BYTES", 1)
    run = _run(tmp_path, "r", episodes=3)
    for i in range(3):
        run.append(make_record(arm="eve", task="T@s", episode_id=i, seed=i, verifier_calls=1))
    _audit(run, "eve", [5, 6, 7])
    rows = _data(write_html_report(run.out_dir))["groups"]["T@s|eve"]["rows"]
    assert [r["cf"][0] for r in rows] == [0, 1, 2]
    assert [_calls(run.out_dir, r["cf"])["calls"][0]["choice"] for r in rows] == [5, 6, 7]
    assert sorted(p.name for p in (run.out_dir / ASSETS_DIR / "calls").iterdir()) == ["0.js", "1.js", "2.js"]


@pytest.mark.parametrize("case", ["workers", "missing_call", "by_id"])
def test_html_report_never_guesses_which_episode_a_call_belongs_to(tmp_path, case):
    run = _run(tmp_path, "r", episodes=2, workers=2 if case in ("workers", "by_id") else 1)
    for i in range(2):
        run.append(make_record(arm="base", task="T@s", episode_id=i, seed=i))
        run.append(make_record(arm="eve", task="T@s", episode_id=i, seed=i, verifier_calls=2))
    if case == "by_id":  # calls that name their episode are matched on it, whatever the order
        _audit(run, "eve", [0, 1, 2, 3], episode_ids=[1, 0, 1, 0])
    else:
        _audit(run, "eve", [0, 1, 2] if case == "missing_call" else [0, 1, 2, 3])
    data = _data(write_html_report(run.out_dir))
    rows = {r["id"]: r for r in data["groups"]["T@s|eve"]["rows"]}
    if case == "by_id":
        assert [c["choice"] for c in _calls(run.out_dir, rows[1]["cf"])["calls"]] == [0, 2]
        assert data["loose"] == []
        return
    assert rows[0]["cf"] is None and rows[1]["cf"] is None
    (loose,) = data["loose"]
    assert loose["n"] == (3 if case == "missing_call" else 4)
    assert ("2 worker processes" if case == "workers" else "3 calls on disk, 4 in the episode records") in loose["note"]
    assert len(_calls(run.out_dir, loose["cf"])["calls"]) == loose["n"]


@pytest.mark.parametrize("resumed", [False, True])
def test_html_report_of_a_run_in_progress(tmp_path, resumed):
    run = _run(tmp_path, "r", episodes=5)
    if resumed:  # a killed episode's calls may sit before those of later episodes: no matching by order
        m = run.read_manifest()
        run.write_manifest({**m, "resumed": [{"argv": ["eve-eval", "--resume"], "config": m["config"]}]})
    run.append(make_record(arm="base", task="T@s", episode_id=0, seed=0))
    run.append(make_record(arm="eve", task="T@s", episode_id=0, seed=0, verifier_calls=1))
    _audit(run, "eve", [0, 1, 2])  # episode 1 of eve is running: its 2 calls are on disk, its record is not
    page = write_html_report(run.out_dir)
    data = _data(page)
    assert "2 episodes recorded of 10 (run in progress or incomplete)" in page.read_text()
    assert "no Sankey image yet" in page.read_text()
    (row,) = data["groups"]["T@s|eve"]["rows"]
    if resumed:
        assert row["cf"] is None and data["loose"][0]["n"] == 3
        return
    assert [c["choice"] for c in _calls(run.out_dir, row["cf"])["calls"]] == [0]
    assert data["loose"][0]["n"] == 2 and "in progress" in data["loose"][0]["note"]


def test_html_report_of_a_merged_run_links_the_shards_files(tmp_path):
    shards = []
    for k in range(2):
        run = _run(tmp_path, f"s{k}", episodes=2)
        run.append(make_record(arm="eve", task="T@s", episode_id=k, seed=k, verifier_calls=1))
        _audit(run, "eve", [10 + k])
        shards.append(run.out_dir)
    merge_runs(shards, tmp_path / "merged")
    out = tmp_path / "merged"
    data = _data(write_html_report(out))
    rows = {r["id"]: r for r in data["groups"]["T@s|eve"]["rows"]}
    for k in range(2):
        payload = _calls(out, rows[k]["cf"])
        assert [c["choice"] for c in payload["calls"]] == [10 + k]
        image = payload["calls"][0]["image"]
        assert image.startswith(f"../s{k}/verifier_calls/") and (out / image).is_file()


def test_html_report_cost_benefit_figure_with_several_verifying_arms(tmp_path):
    run = _run(tmp_path, "r", episodes=2, arms=("base", "a", "b"))
    for arm, calls in (("base", 0), ("a", 2), ("b", 8)):
        for i in range(2):
            run.append(make_record(arm=arm, task="T@s", episode_id=i, seed=i, verifier_calls=calls,
                                   success_once=calls > 4 or i == 0))
    text = write_html_report(run.out_dir).read_text()
    (svg,) = re.findall(r'<svg class="costbenefit".*?</svg>', text, re.S)
    assert svg.count("<circle") == 3
    assert "b: 2/2 = 1.000" in svg and "8.00 calls/ep" in svg
    (frontier,) = re.findall(r'<polyline class="frontier" points="([^"]*)"', svg)
    assert len(frontier.split()) == 2  # base (0 calls, 0.5), then b (8 calls, 1.0); a (0.5) is no better than base


def test_html_report_of_1000_episodes_stays_small_and_paginated(tmp_path):
    run = _run(tmp_path, "r", episodes=1200)
    lines = []
    for arm in ("base", "eve"):
        for i in range(1200):
            r = make_record(arm=arm, task="T@s", episode_id=i, seed=i, success_once=bool(i % 3),
                            verifier_calls=0, events=["contact", "grasped"], failure_label="drop_failure")
            lines.append(json.dumps(r))
    run.episodes_path.write_text("\n".join(lines) + "\n")
    page = write_html_report(run.out_dir, page_size=40)
    data = _data(page)
    assert data["pageSize"] == 40 and len(data["groups"]["T@s|eve"]["rows"]) == 1200
    # NOTE: the page holds the rows, not the DOM: report.js renders pageSize rows per table
    assert page.stat().st_size < 400 * 2400 + 100_000


def test_html_report_escapes_what_it_inlines(tmp_path):
    run = _run(tmp_path, "r", episodes=1, arms=("base",))
    run.append(make_record(arm="base", task="T@s", episode_id=0, seed=0, failure_label="</script><b>x",
                           error="boom </script>"))
    text = write_html_report(run.out_dir).read_text()
    assert "</script><b>x" not in text
    assert _data(run.out_dir / REPORT_NAME)["groups"]["T@s|base"]["rows"][0]["label"] == "error"


def test_eve_eval_report_command(tmp_path, capsys):
    from eve_gym.cli.eval import main as cli_main

    run = _run(tmp_path, "r", episodes=1, arms=("base",))
    run.append(make_record(arm="base", task="T@s", episode_id=0, seed=0))
    cli_main(["report", str(run.out_dir)])
    assert f"report: {(run.out_dir / REPORT_NAME).resolve()}" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        report_main(["html", str(tmp_path / "nothing")])
    assert e.value.code == 2
    assert "is not an evaluation folder" in capsys.readouterr().err


# ---------------------------------------------------------------------- the page in a real browser
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars", "--enable-logging=stderr", "--v=0"]

# Injected at the top of a copy of the page: every JS error, console.error and failed resource is collected.
HARNESS = """<script>
window.__errs = [];
addEventListener("error", (e) => {
  __errs.push(e.message || ("failed to load " + (e.target.src || e.target.href)));
}, true);
addEventListener("unhandledrejection", (e) => { __errs.push("unhandled rejection " + e.reason); });
for (const k of ["error", "warn"]) {
  const f = console[k];
  console[k] = (...a) => { __errs.push(k + ": " + a.join(" ")); f(...a); };
}
</script>"""

# Injected after HARNESS into a page that _served_render serves: once the video has its metadata (or failed) and
# every image of the episode panel has loaded (or failed), or after REPORT_AFTER_MS of real time, the page POSTs
# the errors, the video's readyState, each image's state and its DOM to the server. It waits on the media's own
# events, not on a clock: a video's metadata decodes off the page's thread, so the fixed wait this replaced
# (1.5 s of Chromium's virtual time, then --dump-dom) sampled readyState 0 on a loaded machine (CI, 2026-12-24).
REPORT_AFTER_MS = 60_000
REPORTER = """<script>
const __settled = (x, ok, event) => new Promise((done) => {
  if (!x || ok(x)) return done();
  x.addEventListener(event, done, {once: true});
  x.addEventListener("error", done, {once: true});
});
addEventListener("load", async () => {
  const v = document.querySelector("video"), imgs = [...document.querySelectorAll("#detail img")];
  await Promise.race([
    Promise.all([__settled(v, (x) => x.readyState >= 1 || x.error, "loadedmetadata"),
                 ...imgs.map((i) => __settled(i, (x) => x.complete, "load"))]),
    new Promise((done) => setTimeout(done, REPORT_AFTER_MS))]);
  await fetch("/__harness", {method: "POST", body: JSON.stringify({errors: __errs, video: v ? v.readyState : null,
    images: imgs.map((i) => [i.getAttribute("src"), i.complete && i.naturalWidth > 0]),
    html: document.documentElement.outerHTML})});
});
</script>""".replace("REPORT_AFTER_MS", str(REPORT_AFTER_MS))


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


#: one Chromium page load (seconds on a quiet machine); the real-run test loads three, all inside setup.cfg's 600 s
RENDER_TIMEOUT_S = 120


def _render(browser: str, page: Path, fragment: str, tmp_path: Path, mode: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([browser, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'chromium-profile'}",
                           "--virtual-time-budget=8000", *mode, page.as_uri() + fragment],
                          capture_output=True, text=True, timeout=RENDER_TIMEOUT_S, stdin=subprocess.DEVNULL,
                          cwd=tmp_path)


def _served_render(browser: str, folder: Path, page: str, fragment: str, tmp_path: Path) -> tuple[dict, str]:
    """Serve ``folder`` on loopback, open ``page`` (carrying REPORTER) in headless Chromium, and return what the page
    POSTed and Chromium's stderr. Chromium runs in real time, not virtual time, until the page reports."""
    import functools
    import http.server
    import threading

    from eve_gym.testing.policy_servers import stop

    posted: list[bytes] = []
    reported = threading.Event()

    class Handler(http.server.SimpleHTTPRequestHandler):
        def do_POST(self):  # noqa: N802 (http.server's name)
            posted.append(self.rfile.read(int(self.headers["Content-Length"])))
            self.send_response(204)
            self.end_headers()
            reported.set()

        def log_message(self, *args):  # quiet: the test reads Chromium's stderr, not the server's
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(folder)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_port}/{page}{fragment}"
    stderr_lines: list[str] = []
    try:
        proc = subprocess.Popen([browser, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'chromium-profile'}",
                                 "--window-size=1400,40000", url], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True, stdin=subprocess.DEVNULL, cwd=tmp_path)
        try:
            reader = threading.Thread(target=lambda: stderr_lines.extend(proc.stderr), daemon=True)
            reader.start()
            in_time = reported.wait(RENDER_TIMEOUT_S)
        finally:
            stop(proc)  # terminate, kill after 10 s
    finally:
        server.shutdown()
        server.server_close()
    reader.join(timeout=10)
    stderr = "".join(stderr_lines)
    assert in_time, f"the page did not report within {RENDER_TIMEOUT_S} s; Chromium's stderr ends: {stderr[-2000:]}"
    return json.loads(posted[0]), stderr


@pytest.mark.sim
@pytest.mark.vlm
@pytest.mark.slow
def test_report_of_a_real_run_renders_in_headless_chromium(tmp_path, capsys):
    browser = _chromium()
    if browser is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is missing in CI: scripts/setup.sh installs Debian's chromium package")
        pytest.skip("LOUD SKIP: chromium is not installed (apt-get install -y chromium; scripts/setup.sh does it), "
                    "so report.html is NOT checked in a browser here")
    from eve_gym.eval.config import EvalConfig, VerifierBackendConfig
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.presets import ARMS
    from eve_gym.testing import ScriptedVLMServer

    out = tmp_path / "run"
    # 24 steps, not the task's 50: 3 replans of the steered arm, each asking pivot and primitive, so the 6 requests
    # meet each of the 3 cycled replies twice (ok, repaired, failed), whatever order the two verifiers ask in
    with ScriptedVLMServer(replies=["valid", "trailing_comma", "malformed"], cycle=True) as server:
        cfg = EvalConfig(tasks=("PickCube-v1@qpos0.2",), arms=(ARMS["base"], ARMS["always"]), episodes=1,
                         num_candidates=4, max_episode_steps=24, workers=1, videos=1, out=str(out),
                         verifier=VerifierBackendConfig(backend="vlm", vlm_base_url=(server.base_url,),
                                                        vlm_model="test-model", sensor_size=128, image_size=224))
        run_eval(cfg, argv=["test"], progress=True)
    page = out / REPORT_NAME
    assert page.is_file(), "run_eval did not write report.html"
    assert f"report: {page.resolve()}" in capsys.readouterr().out  # what `make demo` ends with
    probe = out / "report_probe.html"  # beside the page, so that its relative links resolve alike
    probe.write_text(page.read_text(encoding="utf-8").replace("<head>", "<head>" + HARNESS + REPORTER, 1),
                     encoding="utf-8")
    fragment = "#ep=" + "PickCube-v1%40qpos0.2%7Calways%7C0"  # opens the steered episode's details
    # NOTE: a tall window, so that every lazily loaded image of the episode panel is in view and loads
    harness, stderr = _served_render(browser, out, probe.name, fragment, tmp_path)
    html = harness["html"]
    console = [line for line in stderr.splitlines() if ":CONSOLE" in line]
    assert not console, console
    assert harness["errors"] == [], harness["errors"]
    assert 'data-ready="1"' in html
    # the paired table, the Sankey, the episode tables, the opened episode with its video and calls
    assert '<table class="paired">' in html and "Wilson 95%" in html
    assert re.search(r'<img loading="lazy" alt="Sankey base to always" src="sankey/[^"]+\.png">', html)
    assert html.count('<table class="episodes"') == 2
    assert re.search(r'<video [^>]*src="videos/PickCube-v1_qpos0\.2__always__ep0\.mp4"', html)
    assert harness["video"] is not None and harness["video"] >= 1, "the episode video did not load"
    n_calls = len(re.findall(r'<div class="call" data-verifier="(pivot|primitive)">', html))
    assert n_calls >= 2 and n_calls == len(harness["images"])
    assert all(ok for _, ok in harness["images"]), harness["images"]
    assert all(src.startswith("verifier_calls/") for src, _ in harness["images"])
    assert {"ok", "repaired", "failed"} <= set(re.findall(r'<td class="status (\w+)">', html))
    assert "candidate " in html and "abstained" in html and '<pre class="prompt">' in html
    # the same run as if two workers had run it with a log that names no episode (as logs did before the
    # audit context): its calls are listed per arm, unmatched, and open alike
    copy = tmp_path / "as_two_workers"
    shutil.copytree(out, copy)
    for log in copy.glob("verifier_calls/*/verifier_calls.jsonl"):
        lines = [json.loads(x) for x in log.read_text(encoding="utf-8").splitlines() if x.strip()]
        assert lines and all("episode_id" in x["meta"] for x in lines)  # the run names each call's episode
        for x in lines:
            x["meta"].pop("episode_id", None)
            x["meta"].pop("seed", None)
        log.write_text("".join(json.dumps(x) + "\n" for x in lines), encoding="utf-8")
    run = RunDirectory(copy)
    manifest = run.read_manifest()
    manifest["config"]["workers"] = 2
    run.write_manifest(manifest)
    loose_page = write_html_report(copy)
    opener = '<script>addEventListener("load", () => { document.querySelector("details.loose").open = true; })</script>'
    probe = copy / "report_probe.html"
    probe.write_text(loose_page.read_text(encoding="utf-8").replace("<head>", "<head>" + HARNESS + opener, 1),
                     encoding="utf-8")
    dom = _render(browser, probe, "", tmp_path, ["--window-size=1400,40000", "--dump-dom"])
    assert not [line for line in dom.stderr.splitlines() if ":CONSOLE" in line]
    assert "2 worker processes" in dom.stdout
    assert len(re.findall(r'<div class="call" data-verifier="(pivot|primitive)">', dom.stdout)) == n_calls
    shot = tmp_path / "report.png"
    proc = _render(browser, page, fragment, tmp_path, ["--window-size=1400,1100", f"--screenshot={shot}"])
    assert proc.returncode == 0 and shot.is_file() and shot.stat().st_size > 10_000, proc.stderr[-2000:]
    print(f"report screenshot (test artefact): {shot}")


def test_run_eval_report_failure_does_not_end_the_run(tmp_path, monkeypatch, caplog):
    import eve_gym.reporting.html_report as hr

    run = _run(tmp_path, "r", episodes=1, arms=("base",))
    run.append(make_record(arm="base", task="T@s", episode_id=0, seed=0))
    monkeypatch.setattr(hr, "_asset", lambda name: (_ for _ in ()).throw(OSError("disk full")))
    assert hr.try_write_html_report(run.out_dir) is None
    assert "could not write report.html" in caplog.text
    assert sorted(p.name for p in run.out_dir.iterdir()) == ["episodes.jsonl", "manifest.json"]  # no temp left


def test_html_report_flags_image_files_that_two_processes_wrote(tmp_path):
    from eve_gym.verifiers.audit import AuditLog
    from eve_gym.verifiers.base import VerifierOutput

    run = _run(tmp_path, "r", episodes=1, workers=2)
    run.append(make_record(arm="eve", task="T@s", episode_id=0, seed=0, verifier_calls=2))
    folder = run.out_dir / "verifier_calls" / "T_s__eve"
    logs = [AuditLog(folder), AuditLog(folder)]  # as two worker processes open it: both start at index 0
    for log in logs:
        log.record(VerifierOutput("pivot", None, parse_status="abstain", image_sent=np.zeros((4, 4, 3), np.uint8)),
                   {"env_idx": 0})
    (loose,) = _data(write_html_report(run.out_dir))["loose"]
    calls = _calls(run.out_dir, loose["cf"])["calls"]
    assert [c["index"] for c in calls] == [0, 0]
    assert [c["image_shared"] for c in calls] == [True, True]


def test_episode_table_sorts_filters_and_paginates_in_chromium(tmp_path):
    browser = _chromium()
    if browser is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is missing in CI: scripts/setup.sh installs Debian's chromium package")
        pytest.skip("LOUD SKIP: chromium is not installed, so the episode table is NOT checked in a browser")
    run = _run(tmp_path, "r", episodes=60)
    for arm in ("base", "eve"):
        for i in range(60):
            ok = (i % 2 == 0) if arm == "base" else (i % 3 != 1)
            run.append(make_record(arm=arm, task="T@s", episode_id=i, seed=1000 + i, success_once=ok,
                                   latency={"total_s": float((i * 37) % 60)}))
    page = write_html_report(run.out_dir, page_size=25)
    act = """<script>addEventListener("load", () => {
  const t = document.querySelector('details.group[data-group="T@s|eve"]');
  const th = [...t.querySelectorAll("th")].find((x) => x.textContent.startsWith("latency"));
  th.click(); th.click();  // descending
  const first = t.querySelector("tbody tr").dataset.episode;
  const next = [...t.querySelectorAll("button")].find((b) => b.textContent.startsWith("next"));
  next.click(); next.click();
  const info = t.querySelector(".pageinfo").textContent, rows = t.querySelectorAll("tbody tr").length;
  const sel = t.querySelector("select"); sel.value = "rescued"; sel.dispatchEvent(new Event("change"));
  const rescued = [...t.querySelectorAll("tbody tr")].map((r) => r.dataset.episode);
  const o = document.createElement("pre"); o.id = "__act";
  o.textContent = JSON.stringify({first, info, rows, rescued}); document.body.append(o);
});</script>"""
    probe = run.out_dir / "report_probe.html"
    probe.write_text(page.read_text(encoding="utf-8").replace("<head>", "<head>" + HARNESS + act, 1), encoding="utf-8")
    dom = _render(browser, probe, "", tmp_path, ["--dump-dom"])
    assert not [line for line in dom.stderr.splitlines() if ":CONSOLE" in line]
    got = json.loads(re.search(r'<pre id="__act">(.*?)</pre>', dom.stdout, re.S).group(1).replace("&quot;", '"'))
    slowest = max(range(60), key=lambda i: ((i * 37) % 60, -i))
    assert got["first"] == str(slowest)
    assert got["info"] == "page 3 of 3 (60 episodes)" and got["rows"] == 10
    # rescued: failed under base (odd i), succeeded under eve (i % 3 != 1)
    assert sorted(map(int, got["rescued"])) == [i for i in range(60) if i % 2 == 1 and i % 3 != 1]


def test_eve_eval_merge_writes_the_report_of_the_merged_folder(tmp_path, capsys):
    from eve_gym.cli.eval import main as cli_main

    shards = []
    for k in range(2):
        run = _run(tmp_path, f"s{k}", episodes=2)
        for arm in ("base", "eve"):
            run.append(make_record(arm=arm, task="T@s", episode_id=k, seed=k, success_once=arm == "eve"))
        shards.append(str(run.out_dir))
    cli_main(["merge", *shards, "--out", str(tmp_path / "merged")])
    page = tmp_path / "merged" / REPORT_NAME
    assert f"report: {page.resolve()}" in capsys.readouterr().out
    marks = [r["mark"] for r in _data(page)["groups"]["T@s|eve"]["rows"]]
    assert marks == ["rescued", "rescued"]
    assert 'src="sankey/T_s__base_to_eve.png"' in page.read_text()  # merge wrote the Sankey first
