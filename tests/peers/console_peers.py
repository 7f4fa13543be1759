#!/usr/bin/env python3
"""The console of a real run, seen by software no one here wrote.

    console_peers.py BIN_DIR REPO OUT_DIR

Starts the demo (short, unrecorded) with `BIN_DIR/supervisor`, then:

- pyigtl (PyPI) connects to the console's OpenIGTLink server as 3D Slicer
  would and receives IMAGE and TRANSFORM. Its `ijk_to_world_matrix` and
  dimensions must agree with the tracking grid the stage published (the
  console's /api/state) placed at the probe's pose, and the transform with
  the arm's telemetry at that acquisition (robot.csv). The voxels as pyigtl
  decoded them go to OUT/igtl-images.f32 and .json (then OUT/igtl-done),
  for tests/console.rs to hold against the volumes the beamform stage
  published.
- headless Chromium (Debian's, driven by Playwright) opens the page: the
  projections are drawn (a screenshot of each canvas is not uniform), the numbers change over
  two seconds, the update rate is at least 10 a second, and a click on E-STOP
  brings the arm to rest within safety.estop_rest_within_ms while
  acquisition goes on (checked from the run folder at the end).

Prints one JSON object of figures (update rate, latencies, CPU share) and
exits non-zero with the reason when a check fails.
"""

import io
import json
import os
import subprocess
import sys
import time

import numpy as np
import pyigtl
from PIL import Image
from playwright.sync_api import sync_playwright

CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")


def fail(why):
    print(f"console_peers: {why}", file=sys.stderr)
    sys.exit(1)


def check(ok, why):
    if not ok:
        fail(why)


def wait_for(path, seconds):
    end = time.time() + seconds
    while not os.path.exists(path):
        if time.time() > end:
            fail(f"{path} did not appear within {seconds} s")
        time.sleep(0.05)


def arm_samples(run_dir):
    with open(os.path.join(run_dir, "robot.csv")) as f:
        header = f.readline().strip().split(",")
        rows = [line.strip().split(",") for line in f if line.strip()]
    col = {name: i for i, name in enumerate(header)}
    return header, col, rows


def raw_igtl_latency_ms(port, seconds):
    """Acquisition to receipt of each IMAGE on a bare socket (no pyigtl):
    the header's timestamp against the clock when the body is in."""
    import socket
    import struct
    s = socket.create_connection(("127.0.0.1", port))
    s.settimeout(5)

    def exactly(n):
        b = b""
        while len(b) < n:
            more = s.recv(n - len(b))
            check(more, "the OpenIGTLink server closed the connection")
            b += more
        return b

    out, end = [], time.time() + seconds
    while time.time() < end:
        head = exactly(58)
        stamp, size = struct.unpack(">QQ", head[34:50])
        exactly(size)
        if head[2:14].rstrip(b"\0") == b"IMAGE":
            out.append((time.time() - ((stamp >> 32) + (stamp & 0xFFFFFFFF) / 2**32)) * 1e3)
    s.close()
    return out


def main():
    bin_dir, repo, out = sys.argv[1], sys.argv[2], sys.argv[3]
    run_dir = os.path.join(out, "run")
    duration_s = 14
    sup = subprocess.Popen(
        [os.path.join(bin_dir, "supervisor"), "start", os.path.join(repo, "pipelines/demo.toml"), "--out", run_dir, "--quiet",
         "--set", f"run.duration_s={duration_s}", "--set", "record.enabled=false", "--set", "motion.range_mm=10", "--set", "run.seed=21"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    figures = {}
    try:
        console_json = os.path.join(run_dir, "console.json")
        wait_for(console_json, 30)
        time.sleep(0.2)
        with open(console_json) as f:
            c = json.load(f)
        mono_minus_unix = time.monotonic() - time.time()

        # Slicer's side: pyigtl as the client.
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", c["igtl_port"])
        pairs = []
        end = time.time() + 20
        while len(pairs) < 5 and time.time() < end:
            image = client.wait_for_message("TrackingVolume", timeout=5)
            transform = client.wait_for_message("ProbeToWorld", timeout=5)
            if image is None or transform is None:
                continue
            received = time.time()
            if abs(image.timestamp - transform.timestamp) < 1e-6:
                pairs.append((image, transform, received))
        client.stop()
        check(len(pairs) >= 3, f"pyigtl received {len(pairs)} IMAGE+TRANSFORM pairs of one acquisition in 20 s")
        # The voxels as pyigtl decoded them, for the caller to hold against
        # the volumes the beamform stage published: raw float32, each image
        # (k, j, i) in C order, and their timestamps.
        with open(os.path.join(out, "igtl-images.f32"), "wb") as f:
            for image, _, _ in pairs:
                f.write(np.ascontiguousarray(image.image, dtype="<f4").tobytes())
        with open(os.path.join(out, "igtl-images.json"), "w") as f:
            json.dump({"shape": list(pairs[0][0].image.shape), "timestamps_unix_s": [image.timestamp for image, _, _ in pairs]}, f)
        open(os.path.join(out, "igtl-done"), "w").close()

        import urllib.request
        req = urllib.request.Request(f"http://127.0.0.1:{c['http_port']}/api/state", headers={"Authorization": "Bearer " + c["token"]})
        state = json.load(urllib.request.urlopen(req, timeout=5))
        grid = state["volume"]
        nx, ny, nz = grid["dims"]
        latencies = []
        for image, transform, received in pairs:
            m = image.ijk_to_world_matrix
            t = transform.matrix
            check(image.image.shape == (nz, ny, nx), f"pyigtl image shape {image.image.shape}, the grid is {grid['dims']} (x, y, z)")
            check(np.allclose(np.diag(m)[:3], grid["spacing_mm"], atol=1e-5), f"spacing {np.diag(m)[:3]} against {grid['spacing_mm']}")
            check(np.allclose(m[:3, :3], np.diag(grid["spacing_mm"]), atol=1e-5), f"axes {m[:3, :3]}")
            check(np.allclose(t[:3, :3], np.eye(3)), f"a translation: {t}")
            # The image is the grid (probe frame) placed where the probe was.
            check(np.allclose(m[:3, 3] - t[:3, 3], grid["origin_mm"], atol=1e-3), f"origin {m[:3, 3]} - probe {t[:3, 3]} != grid origin {grid['origin_mm']}")
            check(np.isfinite(image.image).all() and image.image.max() > 0, "finite voxels with an echo")
            latencies.append((received - image.timestamp) * 1e3)
        figures["igtl_latency_ms_p50"] = float(np.median(latencies))
        figures["igtl_latency_ms_max"] = float(np.max(latencies))
        raw = raw_igtl_latency_ms(c["igtl_port"], 2.0)
        check(len(raw) >= 10, f"{len(raw)} images in 2 s on a bare socket")
        figures["igtl_raw_latency_ms_p50"] = float(np.median(raw))
        figures["igtl_raw_latency_ms_max"] = float(np.max(raw))

        # The page in a browser no one here wrote.
        url = c["url"]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(url)
            page.wait_for_function("document.getElementById('volume-info').dataset.frame !== undefined", timeout=15000)
            first_text = page.inner_text("#estimate")
            first_updates = page.evaluate("updates")
            first_frame = int(page.get_attribute("#volume-info", "data-frame"))
            t0 = time.time()
            time.sleep(2.0)
            rate = (page.evaluate("updates") - first_updates) / (time.time() - t0)
            later_text = page.inner_text("#estimate")
            later_frame = int(page.get_attribute("#volume-info", "data-frame"))
            check(later_text != first_text, f"the numbers did not change over 2 s: {first_text!r}")
            check(later_frame > first_frame, "the volume did not change over 2 s")
            check(rate >= 10, f"{rate:.1f} updates a second in the browser (at least 10)")
            figures["browser_updates_per_s"] = rate
            spread = page.evaluate("""() => {
                const c = document.getElementById('mip-front'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                let lo = 255, hi = 0; for (let i = 0; i < d.length; i += 4) { lo = Math.min(lo, d[i]); hi = Math.max(hi, d[i]); } return hi - lo; }""")
            check(spread > 100, f"the projection is near uniform (grey levels span {spread})")
            shot = os.path.join(out, "console.png")
            page.screenshot(path=shot)
            figures["screenshot"] = shot
            # The screenshot itself: each projection's canvas, as drawn on the screen, is not uniform.
            for canvas in ("mip-top", "mip-front", "mip-side"):
                png = page.locator("#" + canvas).screenshot()
                grey = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)
                check(grey.max() - grey.min() > 100 and grey.std() > 10, f"the screenshot of {canvas} is near uniform (spread {grey.max() - grey.min()}, SD {grey.std():.1f})")
            # Acquisition to the page's drawing, as the page works it out.
            ages = page.evaluate("""async () => { const out = [];
                for (let i = 0; i < 40; i++) { out.push(parseFloat(document.getElementById('volume-info').dataset.latencyMs));
                    await new Promise(r => setTimeout(r, 53)); } return out; }""")
            ages = [a for a in ages if a == a]
            check(len(ages) > 30, f"the page reports when it drew each volume: {ages}")
            figures["page_latency_ms_p50"] = float(np.median(ages))
            figures["page_latency_ms_p99"] = float(np.percentile(ages, 99))
            page.click("#estop")
            page.wait_for_function("document.getElementById('arm-state').textContent.includes('EmergencyStop')", timeout=5000)
            figures["estop_clicked_unix_s"] = time.time()
            browser.close()
    finally:
        stderr = sup.communicate(timeout=120)[1]
    check(sup.returncode == 0, f"the run failed ({sup.returncode}): {stderr[-2000:]}")
    with open(os.path.join(run_dir, "report.json")) as f:
        report = json.load(f)
    check(report["frames_acquired"] == 85 * duration_s, f"acquisition goes on through the console's e-stop: {report['frames_acquired']} frames")
    check(report["safety"]["estops"] == 1, f"one e-stop: {report['safety']}")
    bound = next(float(l.split("=")[1]) for l in open(os.path.join(run_dir, "pipeline.toml")) if l.startswith("estop_rest_within_ms"))
    rest = report["safety"]["longest_estop_to_rest_ms"]
    check(0 < rest <= bound, f"at rest {rest} ms after the e-stop (bound {bound} ms)")
    events = [json.loads(l) for l in open(os.path.join(run_dir, "events.jsonl")) if l.strip()]
    check(any(e["cause"] == "estop-requested" and e.get("source") == "console" for e in events), f"the console's e-stop in events.jsonl: {events}")
    # Each transform against the arm's own record at that acquisition.
    header, col, rows = arm_samples(run_dir)
    t_ns = np.array([float(r[col["t_ns"]]) for r in rows])
    pos = np.array([[float(r[col[k]]) for k in ("act_x", "act_y", "act_z")] for r in rows])
    for image, transform, _ in pairs:
        t_mono_ns = (transform.timestamp + mono_minus_unix) * 1e9
        i = int(np.argmin(abs(t_ns - t_mono_ns)))
        check(abs(t_ns[i] - t_mono_ns) < 20e6, "telemetry within 20 ms of the acquisition")
        d = np.linalg.norm(pos[i] - transform.matrix[:3, 3])
        check(d < 0.2, f"the transform is {d:.3f} mm from the arm's telemetry")
    figures["console_cpu_share"] = report["cpu"]["stages"]["console"]["share"]
    figures["loop_latency_ms_p50"] = report["loop_latency_ms"]["p50"]
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
