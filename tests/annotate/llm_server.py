"""An OpenAI-compatible chat-completions server for the annotate tests: real HTTP on 127.0.0.1 (a
ThreadingHTTPServer in a thread), answering as a well-behaved vision LLM would, with scripted faults.

The "model" is an oracle built from the prepared split: the description call (the one with images) is
answered from the frame its first image belongs to (the frame's annotated objects, written as the
prompt asks); the reasoning call copies the History and Meta action lines the prompt gives; the
direction call names the frame's labelled direction. `script` holds faults for the next requests, in
order: "429", "500", "sleep" (longer than the client's timeout, then a normal reply), "malformed"
(a 200 whose body is not JSON), "refusal", "wrong_action" (a chain ending in another meta action).
Every request body is kept (`bodies`), with the headers (`headers`), for the tests to inspect.
"""

from __future__ import annotations

import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from occvla.annotate.cache import request_key
from occvla.core.meta_action import DirectionAction
from occvla.data.cot import CoTConfig, format_scene, scene_mentions

USAGE = {"description": (1600, 60), "reasoning": (500, 70), "direction": (200, 3)}


def completion(text: str | None, usage: tuple[int, int], refusal: str | None = None) -> dict:
    return {"id": "chatcmpl-test", "object": "chat.completion", "created": 0, "model": "test-model",
            "choices": [{"index": 0, "finish_reason": "stop",
                         "message": {"role": "assistant", "content": text, "refusal": refusal}}],
            "usage": {"prompt_tokens": usage[0], "completion_tokens": usage[1], "total_tokens": sum(usage)}}


class OracleLLM:
    def __init__(self, truth_by_image: dict[str, tuple], sleep_s: float = 0.0, delay_s: float = 0.0):
        self.truth_by_image = truth_by_image  # first image URL -> (objects, action)
        self.script: list[str] = []
        self.sleep_s, self.delay_s = sleep_s, delay_s
        self.truth_by_future: dict[str, DirectionAction] = {}
        self.bodies: list[dict] = []
        self.headers: list[dict] = []
        self.lock = threading.Lock()
        self.server = ThreadingHTTPServer(("127.0.0.1", 0), self._handler())
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def __enter__(self) -> OracleLLM:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()

    def keys(self) -> list[str]:
        """The content addresses of the requests received (as annotate computes them)."""
        return [request_key({k: b[k] for k in ("model", "messages", "temperature", "max_tokens")}) for b in self.bodies]

    def _next_fault(self) -> str | None:
        with self.lock:
            return self.script.pop(0) if self.script else None

    def reply(self, body: dict, fault: str | None) -> dict:
        content = body["messages"][0]["content"]
        images = [p["image_url"]["url"] for p in content if p.get("type") == "image_url"]
        text = " ".join(p["text"] for p in content if p.get("type") == "text")
        if fault == "refusal":
            return completion(None, (100, 5), refusal="I can't help with identifying people in images.")
        if images:
            objects, _ = self.truth_by_image[images[0]]
            scene = format_scene(scene_mentions(list(objects), CoTConfig()))
            return completion(f"The ego vehicle is on a road. {scene.removeprefix('Scene: ')}", USAGE["description"])
        if "Classify the manoeuvre" in text:
            direction = self._direction_of(text)
            return completion(direction.text, USAGE["direction"])
        history = re.search(r"^History: .*$", text, re.M).group(0)
        final = re.search(r"^Meta action: (.*), (.*)\.$", text, re.M)
        velocity, direction = final.group(1), final.group(2)
        if fault == "wrong_action":
            direction = "turn left" if direction != "turn left" else "turn right"
        description = text.split("is:\n\n", 1)[1].split("\n\nThe ego vehicle's past", 1)[0]
        scene = "Scene: " + description.removeprefix("The ego vehicle is on a road. ")
        chain = "\n".join([scene, history, f"Reasoning: the ego lane is clear, so the ego vehicle will {velocity} and "
                           f"{direction}.", f"Meta action: {velocity}, {direction}."])
        return completion(chain, USAGE["reasoning"])

    def _direction_of(self, text: str) -> DirectionAction:
        """The direction the oracle reads from the trajectory text: the labelled one of the frame whose
        future it is (the tests register futures in `truth_by_future`), else go straight."""
        future = "\n".join(line for line in text.split("\n") if line.startswith("t = "))
        return self.truth_by_future.get(future, DirectionAction.GO_STRAIGHT)

    def _handler(self):
        llm = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # quiet
                pass

            def _send(self, status: int, payload: bytes, headers: dict | None = None) -> None:
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with llm.lock:
                    llm.bodies.append(body)
                    llm.headers.append({k.lower(): v for k, v in self.headers.items()})
                fault = llm._next_fault()
                if llm.delay_s:
                    time.sleep(llm.delay_s)
                if fault == "429":
                    return self._send(429, b'{"error": {"message": "rate limited", "type": "rate_limit"}}',
                                      {"retry-after-ms": "5"})
                if fault == "500":
                    return self._send(500, b'{"error": {"message": "overloaded"}}', {"retry-after-ms": "5"})
                if fault == "sleep":
                    time.sleep(llm.sleep_s)
                if fault == "malformed":
                    return self._send(200, b'{"id": "chatcmpl-x", "choices": [')
                self._send(200, json.dumps(llm.reply(body, fault)).encode())

        return Handler


def oracle_truth(frames, records, image_size: int) -> dict[str, tuple]:
    from occvla.annotate.frames import view_data_urls

    return {view_data_urls(r, frames.dataroot, image_size)[0]: (r.objects, r.meta_action) for r in records}

