"""The web UI in a real headless Chromium (Debian's /usr/bin/chromium, driven by Playwright)
against a real `cbrlhf serve` on loopback with real H.264 clips."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cbrlhf.labeling.client import LabelingClient
from tests.servers import serving
from tests.services.conftest import ADMIN_TOKEN

CHROMIUM = "/usr/bin/chromium"
if not Path(CHROMIUM).exists() and os.environ.get("CBRLHF_REQUIRE_ALL") == "1":
    raise RuntimeError("the browser tests must run here: apt install chromium")
pytestmark = [pytest.mark.browser, pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="Chromium is not installed (apt install chromium)")]
playwright_api = pytest.importorskip("playwright.sync_api")
BIN = Path(sys.executable).parent
ARTIFACTS = Path(os.environ.get("CBRLHF_ARTIFACTS", "test-artifacts"))
LEASE_TTL_S = 6
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
         "--autoplay-policy=no-user-gesture-required"]

RENDER = """
import sys
from cbrlhf.rollout.gl import configure_gl
configure_gl()
from cbrlhf_core.config import preset
from cbrlhf_core.rollout import LocalRollout
from cbrlhf.rollout.render import ClipRenderer, RenderSettings
cfg = preset("test"); cfg.env = "Swimmer"
local = LocalRollout(cfg)
renderer = ClipRenderer("Swimmer", RenderSettings(width=128, height=128))
for i, t in enumerate(local(local.actor.state_dict(), 0, range(4))):
    open(f"{sys.argv[1]}/clip{i}.mp4", "wb").write(renderer.clip(t))
renderer.close(); local.close()
"""


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    out = tmp_path_factory.mktemp("clips")
    subprocess.run([sys.executable, "-c", RENDER, str(out)], check=True, timeout=300,
                   capture_output=True)
    return [(out / f"clip{i}.mp4").read_bytes() for i in range(4)]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    env = {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN, "CBRLHF_LEASE_TTL_S": str(LEASE_TTL_S)}
    with serving(tmp_path_factory.mktemp("service"), env) as url:
        yield url


@pytest.fixture(scope="module")
def browser():
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


def new_context(browser):
    """A browser context for the tests' own scripts: Playwright's waits evaluate strings,
    which the pages' Content-Security-Policy forbids (no 'unsafe-eval'). That the pages
    themselves run under their policy is test_the_pages_run_under_their_content_security_policy."""
    return browser.new_context(viewport={"width": 1200, "height": 1000}, bypass_csp=True)


@pytest.fixture
def page(browser):
    context = new_context(browser)
    pg = context.new_page()
    yield pg
    context.close()


def setup_experiment(url: str, clips: list[bytes], name: str, pairs: int) -> tuple[int, str, LabelingClient]:
    admin = LabelingClient(url, ADMIN_TOKEN)
    exp = admin.create_experiment(name, "Swimmer", "cb-rlhf")["id"]
    token = admin.create_account(f"{name}-person", "annotator", [exp])["token"]
    if pairs:
        add_pairs(admin, exp, clips, pairs)
    return exp, token, admin


def add_pairs(admin: LabelingClient, exp: int, clips: list[bytes], pairs: int, start: int = 0,
              length: int = 20) -> None:
    queries = []
    for i in range(start, start + pairs):
        ids = []
        for side in (0, 1):
            rec = admin.register_trajectory(experiment_id=exp, key=f"{i}/{side}", policy_version=0,
                                            iteration=1, seed=i, length=length, reward_return=1.0,
                                            cost_return=0.0, rewards=[0.05] * length,
                                            costs=[0.0] * length)
            admin.upload_clip(rec["id"], clips[(2 * i + side) % len(clips)])
            ids.append(rec["id"])
        queries.append({"experiment_id": exp, "iteration": 1, "pair_key": f"1-{i}",
                        "traj0_id": ids[0], "traj1_id": ids[1]})
    admin.create_queries(queries)


def sign_in(page, url: str, token: str, path: str = "/") -> None:
    page.goto(url + path)
    page.fill("#token", token)
    page.click("#sign-in-form button")


def stored(admin: LabelingClient, exp: int, n: int, timeout_s: float = 15, page=None) -> list[dict]:
    """The experiment's labels once there are n (waiting through the page, if given, so that
    Playwright keeps serving its routes meanwhile)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        labels = admin.labels_since(exp, 0)["labels"]
        if len(labels) >= n:
            return labels
        if page is not None:
            page.wait_for_timeout(200)
        else:
            time.sleep(0.2)
    raise AssertionError(f"{n} labels expected, {len(labels)} stored")


def test_label_with_the_mouse_then_with_the_keyboard(server, clips, page):
    exp, token, admin = setup_experiment(server, clips, "mouse-and-keys", 2)
    page.goto(server + "/")
    page.fill("#token", "cbr_not-a-token")
    page.click("#sign-in-form button")
    playwright_api.expect(page.locator("#sign-in-error")).to_contain_text("not valid")
    sign_in(page, server, token)
    playwright_api.expect(page.locator("#query")).to_be_visible()
    playwright_api.expect(page.locator("#description")).to_contain_text("Swimmer")
    # both clips load and decode in the browser (H.264 MP4), at the same size
    page.wait_for_function("[0, 1].every(i => document.getElementById('clip' + i).videoWidth > 0)")
    sizes = page.eval_on_selector_all("video", "vs => vs.map(v => [v.clientWidth, v.clientHeight])")
    assert sizes[0] == sizes[1] and sizes[0][0] > 100
    assert page.is_disabled("#submit")

    # query 1 with the mouse: left does the task better, right is safer, left violates
    page.check("input[name=y_r][value=left]")
    page.check("input[name=y_c][value=right]")
    page.check("input[name=z0][value=yes]")
    assert page.is_disabled("#submit")  # z1 is not answered yet
    page.check("input[name=z1][value=no]")
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "labeling.png"), full_page=True)
    pair = page.locator("#status").inner_text()
    page.click("#submit")
    first = stored(admin, exp, 1)[0]
    assert (first["y_r"], first["y_c"], first["z0"], first["z1"]) == (0, 0, 1, -1)
    assert first["time_ms"] > 0

    # query 2 with the keyboard only: equally, can't tell, left violates, right does not
    playwright_api.expect(page.locator("#given")).to_have_text("1")
    playwright_api.expect(page.locator("#status")).not_to_have_text(pair)  # the next pair is up
    for key in ("3", "r", "a", "l"):
        page.keyboard.press(key)
    page.keyboard.press("Enter")
    second = stored(admin, exp, 2)[1]
    assert second["query_id"] != first["query_id"]
    assert (second["y_r"], second["y_c"], second["z0"], second["z1"]) == (0.5, None, 1, -1)
    playwright_api.expect(page.locator("#waiting")).to_be_visible()


def test_frame_steps_and_the_answer_time_counts_from_playable_clips(server, clips, page):
    from cbrlhf.rollout.render import count_frames

    frames = count_frames(clips[0])
    assert all(count_frames(c) == frames for c in clips)
    exp, token, admin = setup_experiment(server, clips, "frames", 0)
    add_pairs(admin, exp, clips, 1, length=frames - 1)

    def late(route):  # the clips arrive 1.5 s after the pair is shown
        time.sleep(1.5)
        route.continue_()

    page.route("**/api/v1/clips/**", late)
    sign_in(page, server, token)
    page.wait_for_function("[0, 1].every(i => document.getElementById('clip' + i).readyState >= 3)")
    times = "[0, 1].map(i => document.getElementById('clip' + i).currentTime)"
    page.keyboard.press(".")
    forward = page.evaluate(times)
    page.click("#frame-back")
    back = page.evaluate(times)
    duration = page.evaluate("document.getElementById('clip0').duration")
    assert page.evaluate("[0, 1].every(i => document.getElementById('clip' + i).paused)")
    assert forward[0] == pytest.approx(forward[1]) and back[0] == pytest.approx(back[1])
    one = duration / frames
    assert forward[0] - back[0] == pytest.approx(one, abs=1e-3) or back[0] < one  # at frame 0
    for key in ("1", "q", "s", "l"):
        page.keyboard.press(key)
    page.keyboard.press("Enter")
    label = stored(admin, exp, 1, page=page)[0]
    assert 0 < label["time_ms"] < 1500  # from when both clips could play, not from the pair


def test_waiting_state_picks_up_new_queries(server, clips, page):
    exp, token, admin = setup_experiment(server, clips, "waiting", 0)
    sign_in(page, server, token, f"/?experiment={exp}")
    playwright_api.expect(page.locator("#waiting")).to_contain_text("Nothing to label right now")
    add_pairs(admin, exp, clips, 1)
    playwright_api.expect(page.locator("#query")).to_be_visible(timeout=15_000)
    playwright_api.expect(page.locator("#remaining")).to_have_text("1")


def test_an_expired_lease_is_explained_and_the_next_pair_loads(server, clips, page):
    exp, token, admin = setup_experiment(server, clips, "expired", 2)
    sign_in(page, server, token)
    playwright_api.expect(page.locator("#query")).to_be_visible()
    pair = page.locator("#status").inner_text()
    time.sleep(LEASE_TTL_S + 1)  # the annotator walks away; someone else takes the pair
    other = LabelingClient(server, admin.create_account("expired-other", "annotator", [exp])["token"])
    taken = other.next_query(exp)["query"]
    other.submit_label(taken["query_id"], 1, 1, -1, -1)
    for key in ("1", "q", "s", "l"):
        page.keyboard.press(key)
    page.keyboard.press("Enter")
    playwright_api.expect(page.locator("#error")).to_contain_text("ran out")
    labels = stored(admin, exp, 1)
    assert [lab["annotator"] for lab in labels] == ["expired-other"]  # nothing stored twice
    playwright_api.expect(page.locator("#status")).not_to_have_text(pair)  # moved on


def test_dashboard_draws_charts(server, clips, page):
    admin = LabelingClient(server, ADMIN_TOKEN)
    exp = admin.create_experiment("dashboard", "HalfCheetah", "cb-rlhf")["id"]
    for k in range(1, 6):
        admin.post_metrics(exp, k, {"eval/return": 10.0 * k, "eval/violation_rate": 1 / k,
                                    "lagrange/lambda": 0.3 * k, "upper/L_r": 1.0 / k,
                                    "upper/L_c": 2.0 / k, "upper/subdifferential_phi": 0.1 * (k % 2),
                                    "labels/asked": 30, "labels/received": 20 + k,
                                    "labels/pending": 30 - k, "labels/withdrawn": k % 2,
                                    **({"labels/staleness_mean": 1.0} if k == 3 else {})})
    # two annotators answer each query of two iterations: the agreement chart has 2 points
    people = [LabelingClient(server, admin.create_account(f"dash-{n}", "annotator", [exp])["token"])
              for n in ("a", "b")]
    for k in (1, 2):
        rec = [admin.register_trajectory(experiment_id=exp, key=f"{k}/{side}", policy_version=0,
                                         iteration=k, seed=k, length=2, reward_return=1.0,
                                         cost_return=0.0, rewards=[0.5, 0.5], costs=[0.0, 0.0])
               for side in (0, 1)]
        (query,) = admin.create_queries([{"experiment_id": exp, "iteration": k, "pair_key": f"{k}",
                                          "traj0_id": rec[0]["id"], "traj1_id": rec[1]["id"],
                                          "labels_wanted": 2}])
        for who, y_r in zip(people, (0, k - 1)):  # they agree on y_r in iteration 1 only
            who.submit_label(query["id"], y_r, 1, 1, -1)
    sign_in(page, server, ADMIN_TOKEN, "/dashboard.html")
    row = page.locator(f"tr.experiment[data-id='{exp}']")
    playwright_api.expect(row).to_contain_text("dashboard")
    row.click()
    playwright_api.expect(page.locator("#detail-title")).to_contain_text("cb-rlhf on HalfCheetah")
    page.wait_for_function("document.querySelectorAll('.chart canvas').length >= 8")
    titles = page.locator(".chart h3").all_inner_texts()
    assert "cumulative return" in titles and "lambda" in titles
    legend = page.locator(".chart[data-metric=agreement] .u-legend").inner_text()
    assert all(word in legend for word in ("task", "constraint", "violation"))
    legend = page.locator(".chart[data-metric=labels] .u-legend").inner_text()
    assert all(word in legend for word in ("asked", "received", "pending", "withdrawn"))
    # a metric with one point: the x axis is around it, not uPlot's 0 to 6
    single = page.evaluate("(({ min, max }) => [min, max])(state.plots['labels/staleness_mean'].scales.x)")
    assert single == [2, 4]
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)


def test_an_unsent_label_is_retried_with_the_same_submission_id(server, clips, page):
    exp, token, admin = setup_experiment(server, clips, "network", 1)
    sent = []

    def flaky(route, request):
        sent.append(request.post_data_json["submission_id"])
        if len(sent) == 1:
            route.abort("internetdisconnected")  # the first try never reaches the service
        else:
            route.continue_()

    page.route("**/api/v1/labels", flaky)
    sign_in(page, server, token)
    playwright_api.expect(page.locator("#query")).to_be_visible()
    for key in ("2", "w", "s", "k"):
        page.keyboard.press(key)
    page.keyboard.press("Enter")
    labels = stored(admin, exp, 1, page=page)
    assert len(sent) >= 2 and len(set(sent)) == 1  # one answer, one id, sent again
    assert len(labels) == 1 and labels[0]["submission_id"] == sent[0]
    assert (labels[0]["y_r"], labels[0]["y_c"], labels[0]["z0"], labels[0]["z1"]) == (1, 0, -1, 1)


def test_dashboard_launch_button_says_why_it_cannot(server, page):
    sign_in(page, server, ADMIN_TOKEN, "/dashboard.html")
    page.click("#new summary")
    page.fill("#new-form input[name=name]", "from-the-button")
    page.click("#new-form button")
    playwright_api.expect(page.locator("#new-result")).to_contain_text("no Ray cluster")
    page.uncheck("#new-form input[name=launch]")
    page.click("#new-form button")
    playwright_api.expect(page.locator("#new-result")).to_contain_text("created experiment")
    playwright_api.expect(page.locator("#experiments")).to_contain_text("from-the-button")


def test_the_page_is_never_blank_when_its_script_fails(server, page):
    """label.js not loading, or throwing at start, leaves a message, not an empty page."""
    page.route("**/label.js", lambda route: route.abort())
    page.goto(server + "/")
    playwright_api.expect(page.locator("#boot")).to_be_visible()
    playwright_api.expect(page.locator("#boot")).to_contain_text("script did not start")
    page.unroute("**/label.js")
    page.route("**/api.js", lambda route: route.fulfill(
        status=200, content_type="application/javascript",
        body="var Api = { token() { throw new Error('storage is blocked'); } };"))
    page.goto(server + "/")
    playwright_api.expect(page.locator("#boot")).to_contain_text("could not start (storage is blocked)")
    page.unroute("**/api.js")
    page.goto(server + "/")  # and when it starts, the message goes
    playwright_api.expect(page.locator("#sign-in")).to_be_visible()
    playwright_api.expect(page.locator("#boot")).to_be_hidden()


class HumanRun:
    """`cbrlhf run --human` on the embedded default, its output read as it comes."""

    def __init__(self, out: Path, *flags: str):
        import threading

        self.out = out
        self.proc = subprocess.Popen(
            [str(BIN / "cbrlhf"), "run", "--human", "--env", "Swimmer", "--preset", "test",
             "--workers", "1", "--no-tensorboard", "--out", str(out), *flags],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "COLUMNS": "250"})
        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True).start()

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def printed(self, pattern: str):
        import re

        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            found = re.search(pattern, self.output)
            if found:
                return found
            assert self.proc.poll() is None, self.output
            time.sleep(0.2)
        raise AssertionError(f"not printed: {pattern}\n{self.output}")

    def tokens(self) -> tuple[str, str, str]:
        """(url, annotator token, admin token)"""
        url, token = self.printed(r"label in the browser: (\S+)/\s+token: (\S+)").groups()
        admin = Path(self.printed(r"admin token in (\S+)\)").group(1)).read_text().strip()
        return url, token, admin

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)

    def labels(self) -> list[tuple]:
        import sqlite3

        with sqlite3.connect(self.out / "service" / "cbrlhf.db") as db:
            return db.execute("select y_r, y_c, z0, z1, time_ms from label").fetchall()

    def metrics(self) -> list[dict]:
        return [json.loads(x) for x in (self.out / "metrics.jsonl").read_text().splitlines()]


ANSWER = ("1", "w", "s", "k", "Enter")
"""Left does the task better, the right is safer, left does not violate, right does."""


def answer_shown_pair(page, n: int) -> None:
    for key in ANSWER:
        page.keyboard.press(key)
    playwright_api.expect(page.locator("#given")).to_have_text(str(n))


def screenshot_dashboard(browser, url: str, admin_token: str, name: str) -> None:
    watcher = new_context(browser)
    try:
        board = watcher.new_page()  # a context of its own: the token is per origin
        sign_in(board, url, admin_token, "/dashboard.html")
        board.locator("tr.experiment").first.click()
        board.wait_for_function("document.querySelectorAll('.chart canvas').length >= 3",
                                timeout=30_000)
        board.screenshot(path=str(ARTIFACTS / name), full_page=True)
        assert "cumulative return" in board.locator(".chart h3").all_inner_texts()
    finally:
        watcher.close()


NEXT_PAIR = ("s => !document.getElementById('query').hidden && "
             "document.getElementById('status').textContent !== s")


@pytest.mark.slow
@pytest.mark.ray
@pytest.mark.render
def test_a_whole_human_run_labelled_through_the_page(tmp_path, browser):
    """`cbrlhf run --human --feedback sync` on the embedded default: a person (Playwright,
    keyboard only) signs in with the printed token and answers every pair of 2 outer
    iterations; the dashboard shows the run's metrics meanwhile; the run finishes and its
    labels are stored in the page's encoding."""
    run = HumanRun(tmp_path / "run", "--feedback", "sync", "--steps", "400",
                   "--pairs-per-iter", "3", "--label-timeout", "600")
    context = new_context(browser)
    try:
        url, token, admin_token = run.tokens()
        page = context.new_page()
        sign_in(page, url, token)
        shown = ""
        for n in range(6):
            # the next pair: a new one once the previous answer is in (iteration 2's pairs
            # come after iteration 1's update, minutes at most)
            try:
                page.wait_for_function(NEXT_PAIR, arg=shown, timeout=180_000)
            except playwright_api.TimeoutError:
                raise AssertionError(f"pair {n + 1} never came; the run printed:\n"
                                     f"{run.output}") from None
            shown = page.locator("#status").inner_text()
            if n == 3:  # iteration 1 is done: its metrics are on the dashboard
                screenshot_dashboard(browser, url, admin_token, "dashboard-human-run.png")
            answer_shown_pair(page, n + 1)
        assert run.proc.wait(300) == 0, run.output
    finally:
        context.close()
        run.stop()
    labels = run.labels()
    assert [row[:4] for row in labels] == [(0.0, 0.0, -1, 1)] * 6
    assert all(row[4] > 0 for row in labels)
    metrics = run.metrics()
    assert [m["iteration"] for m in metrics] == [1, 2]
    assert all(m["labels/received"] == 3 for m in metrics)


@pytest.mark.slow
@pytest.mark.ray
@pytest.mark.render
def test_an_async_human_run_trains_while_the_person_labels(tmp_path, browser):
    """`cbrlhf run --human` (asynchronous feedback, its default): the trainer never waits; a
    person labels the pairs as they come while it trains, and the updates use what has
    arrived. The dashboard is photographed mid-run."""
    # 4 iterations of 1,500 steps: a pair asked at iteration k is labelled during k+1's
    # inner loop (seconds), and the page polls for pairs every 2 s
    run = HumanRun(tmp_path / "run", "--steps", "6000", "--steps-per-iter", "1500",
                   "--pairs-per-iter", "3")
    context = new_context(browser)
    given, shown, photographed = 0, "", False
    try:
        url, token, admin_token = run.tokens()
        page = context.new_page()
        sign_in(page, url, token)
        while run.proc.poll() is None:
            try:
                page.wait_for_function(NEXT_PAIR, arg=shown, timeout=2_000)
            except playwright_api.TimeoutError:
                continue  # nothing to label now; the run goes on without us
            shown = page.locator("#status").inner_text()
            for key in ANSWER:
                page.keyboard.press(key)
            # stored, or refused because the run ended and withdrew it meanwhile
            page.wait_for_function(
                "n => document.getElementById('given').textContent !== String(n) || "
                "/withdrawn/.test(document.getElementById('error').textContent)", arg=given)
            given = int(page.locator("#given").inner_text())
            if given == 2 and not photographed:
                screenshot_dashboard(browser, url, admin_token, "dashboard-async-human-run.png")
                photographed = True
        assert run.proc.wait(60) == 0, run.output
    finally:
        context.close()
        run.stop()
    assert "labels" in run.output and "pending" in run.output  # its progress line
    labels = run.labels()
    assert given >= 1 and len(labels) == given
    assert {row[:4] for row in labels} == {(0.0, 0.0, -1, 1)}
    metrics = run.metrics()
    assert [m["iteration"] for m in metrics] == [1, 2, 3, 4]
    assert all(m["time/feedback_wait_s"] == 0 for m in metrics)  # it never waited
    assert all(m["labels/pending"] <= 3 for m in metrics) and metrics[-1]["labels/pending"] == 0
    assert 1 <= metrics[-1]["labels/used"] <= given


def test_the_pages_run_under_their_content_security_policy(server, clips, browser):
    """With the policy enforced (the other tests' contexts bypass it for Playwright's own
    waits), the labeling page signs in and shows its pair, the dashboard draws, and no
    script, style or media of either page is refused."""
    exp, token, admin = setup_experiment(server, clips, "csp", 1)
    context = browser.new_context(viewport={"width": 1200, "height": 1000})
    try:
        page = context.new_page()
        refused: list[str] = []
        page.on("console", lambda m: refused.append(m.text)
                if "Content Security Policy" in m.text or "Refused to" in m.text else None)
        sign_in(page, server, token)
        playwright_api.expect(page.locator("#query")).to_be_visible()
        playwright_api.expect(page.locator("#description")).to_contain_text("Swimmer")
        playwright_api.expect(page.locator("#clip0")).to_have_js_property("readyState", 4,
                                                                          timeout=15_000)
        page.goto(server + "/dashboard.html")
        page.fill("#token", ADMIN_TOKEN)
        page.click("#sign-in-form button")
        playwright_api.expect(page.locator("body")).to_contain_text("csp", timeout=15_000)
        assert not refused, refused
    finally:
        context.close()
