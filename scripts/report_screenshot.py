"""The README's screenshot of report.html: a small real run, rendered in headless Chromium.

The run: PickCube-v1@qpos0.2, arms base and always (Pivot + Primitive asked at every replan),
``--episodes`` paired episodes from seed 1000, K = 8, one video per arm, VLM verifiers answered by
the loopback scripted server of eve_gym.testing (valid, repairable and malformed replies in turn),
so every kind of parse status shows. Needs Debian's chromium (scripts/setup.sh installs it).

    .venv/bin/python scripts/report_screenshot.py --out outputs/report_screenshot --png docs/images/report.png
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path
from urllib.parse import quote


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="outputs/report_screenshot", help="run folder (must not hold a run)")
    p.add_argument("--png", default="docs/images/report.png")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--size", default="1400,1500", help="browser window, W,H")
    p.add_argument("--skip-run", action="store_true", help="reuse the run in --out; only rewrite its report.html")
    a = p.parse_args()
    browser = shutil.which("chromium")
    if browser is None:
        sys.exit("report_screenshot: chromium is not installed (apt-get install -y chromium)")
    from eve_gym.eval.config import EvalConfig, VerifierBackendConfig
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.presets import ARMS
    from eve_gym.reporting.html_report import write_html_report
    from eve_gym.testing import ScriptedVLMServer

    task = "PickCube-v1@qpos0.2"
    if a.skip_run:
        write_html_report(a.out)
    else:
        with ScriptedVLMServer(replies=["valid", "trailing_comma", "valid", "malformed"], cycle=True) as server:
            cfg = EvalConfig(tasks=(task,), arms=(ARMS["base"], ARMS["always"]), episodes=a.episodes,
                             num_candidates=8, workers=1, videos=1, out=a.out,
                             verifier=VerifierBackendConfig(backend="vlm", vlm_base_url=(server.base_url,),
                                                            vlm_model="scripted"))
            run_eval(cfg, argv=[sys.argv[0], *sys.argv[1:]])
    page = Path(a.out, "report.html").resolve()
    png = Path(a.png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    profile = Path(a.out, ".chromium-profile").resolve()
    fragment = "#ep=" + quote(f"{task}|always|0", safe="")
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    "--hide-scrollbars", f"--user-data-dir={profile}", "--virtual-time-budget=8000",
                    f"--window-size={a.size}", f"--screenshot={png}", page.as_uri() + fragment],
                   check=True, stdin=subprocess.DEVNULL, capture_output=True, timeout=300)
    shutil.rmtree(profile, ignore_errors=True)
    print(f"screenshot: {png}")


if __name__ == "__main__":
    main()
