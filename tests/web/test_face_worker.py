"""streamer/web/face.js, the preview page's faces' worker, in a real headless Chromium: every frame it is handed
gets an answer, also one it fails to shape (the page hands over the next frame only once the last is answered, so
an unanswered frame would freeze the faces until a reload), and it goes on shaping the frames after."""

import functools
import http.server
import threading

from playwright import sync_api as playwright

from live_helpers import REPO
from test_preview_browser import CHROMIUM, FLAGS, pytestmark  # noqa: F401  (the same browser, skipped alike)

#: In the page: a worker on face.js with no mesh, a frame it cannot shape (no markers at all), then a good frame;
#: resolves to the answers in order and the errors the page's onerror saw.
FAILED_FRAME = """async () => {
  const worker = new Worker("face.js"), answers = [], errors = [];
  worker.onerror = (event) => { errors.push(event.message); event.preventDefault(); };
  const answered = new Promise((resolve) => {
    worker.onmessage = (event) => {
      const m = event.data;
      answers.push({type: m.type, generation: m.generation, error: m.error || null, views: m.views.length,
                    n: m.n === undefined ? null : m.n});
      if (answers.length === 2) resolve();
    };
  });
  const nan = new Float32Array(6).fill(NaN);
  worker.postMessage({type: "mesh", generation: 7, mesh: null, markers: ["a", "b"], regions: {},
                      lighter: null, views: [{name: "markers", drive: "markers", source: "exag"}]});
  worker.postMessage({type: "frame", generation: 7, frame: null, views: ["markers"]});
  worker.postMessage({type: "frame", generation: 7, views: ["markers"],
                      frame: {n: 12, orig: nan, exag: nan, head: null, c: null, w: null}});
  await Promise.race([answered, new Promise((resolve) => setTimeout(resolve, 5000))]);   // or what came by then
  await new Promise((resolve) => setTimeout(resolve, 200));   // the rethrown error reaches onerror
  worker.terminate();
  return {answers, errors};
}"""


def evaluate_beside_the_page(tmp_path, script: str):
    """``script`` evaluated in headless Chromium on a page served from streamer/web over HTTP on 127.0.0.1 (a
    Worker needs an origin), so that ``new Worker("face.js")`` loads the page's own worker."""
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(REPO / "streamer" / "web"))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with playwright.sync_playwright() as p:
            context = p.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM,
                                                           args=FLAGS, headless=True)
            try:
                page = context.new_page()
                page.goto(f"http://127.0.0.1:{server.server_address[1]}/index.html")
                return page.evaluate(script)
            finally:
                context.close()
    finally:
        server.shutdown()
        server.server_close()


def test_a_frame_the_worker_fails_to_shape_is_answered_and_the_next_is_shaped(tmp_path):
    got = evaluate_beside_the_page(tmp_path, FAILED_FRAME)
    assert len(got["answers"]) == 2, got
    first, second = got["answers"]
    assert first["type"] == "faces" and first["generation"] == 7 and first["views"] == 0
    assert first["error"] and "TypeError" in first["error"]
    assert second["type"] == "faces" and second["error"] is None and second["generation"] == 7
    assert len(got["errors"]) == 1 and "TypeError" in got["errors"][0]


#: A new mesh while a frame is in flight: the frame of the old generation is answered under its own generation (the
#: page drops it), a frame still tagged with the old generation after the new mesh gets no answer, and the new
#: generation's frames are shaped.
GENERATIONS = """async () => {
  const worker = new Worker("face.js"), answers = [];
  const done = new Promise((resolve) => {
    worker.onmessage = (event) => {
      const m = event.data;
      answers.push({generation: m.generation, error: m.error || null});
      if (m.generation === 9) resolve();
    };
  });
  const nan = new Float32Array(6).fill(NaN);
  const frame = {n: 1, orig: nan, exag: nan, head: null, c: null, w: null};
  const mesh = (generation) => ({type: "mesh", generation, mesh: null, markers: ["a", "b"], regions: {},
                                 lighter: null, views: [{name: "markers", drive: "markers", source: "exag"}]});
  worker.postMessage(mesh(8));
  worker.postMessage({type: "frame", generation: 8, frame, views: ["markers"]});
  worker.postMessage(mesh(9));
  worker.postMessage({type: "frame", generation: 8, frame, views: ["markers"]});   // stale: no answer
  worker.postMessage({type: "frame", generation: 9, frame, views: ["markers"]});
  await Promise.race([done, new Promise((resolve) => setTimeout(resolve, 5000))]);
  await new Promise((resolve) => setTimeout(resolve, 200));
  worker.terminate();
  return answers;
}"""


def test_a_new_mesh_drops_the_old_generations_frames(tmp_path):
    answers = evaluate_beside_the_page(tmp_path, GENERATIONS)
    assert answers == [{"generation": 8, "error": None}, {"generation": 9, "error": None}]
