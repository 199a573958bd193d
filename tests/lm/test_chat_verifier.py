"""The external verifier against a real HTTP server on loopback that speaks the OpenAI chat API. The
server's "model" is a keyword rule (model name "prefer:<word>"): it answers the letter of the first
option containing the word, with top_logprobs unless the name starts with "nolog"."""

from __future__ import annotations

import json
import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import torch

from models.bundle import Bundle
from models.verifiers import VerifierError
from models.verifiers.chat import ChatVerifier

OPTIONS = ["The robot grasps the cup by the handle and lifts it; the cup stays upright.",
           "The robot grasps the cup by the rim with one finger inside and lifts it.",
           "The gripper knocks the cup over."]


class ChatHandler(BaseHTTPRequestHandler):
    seen: list = []

    def log_message(self, *args):
        pass

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        ChatHandler.seen.append((self.path, self.headers.get("Authorization"), body))
        if self.path != "/v1/chat/completions" or body["model"] == "broken":
            self.send_response(500)
            self.end_headers()
            return
        mode, word = body["model"].split(":")
        user = body["messages"][-1]["content"]
        options = re.findall(r"^([A-Z])\. (.*)$", user, re.M)
        if options:
            answer = next((label for label, text in options if word in text), "?")
            labels = [label for label, _ in options]
        else:
            answer = "Yes" if word in user.split("Behaviour:")[1] else "No"
            labels = ["Yes", "No"]
        content = f"Well, a fine question. The answer is {answer}." if mode == "chatty" else answer
        msg = {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
        if mode == "prefer" and body.get("logprobs"):
            top = [{"token": (" " if i % 2 else "") + label, "logprob": -0.1 if label == answer else -3.0}
                   for i, label in enumerate(labels)]
            msg["logprobs"] = {"content": [{"token": answer, "logprob": -0.1, "top_logprobs": top}]}
        out = json.dumps({"id": "x", "object": "chat.completion", "model": body["model"], "choices": [msg]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)


@pytest.fixture(scope="module")
def server_url():
    server = ThreadingHTTPServer(("127.0.0.1", 0), ChatHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()
    server.server_close()


def test_choose_reads_the_answer_letters_logprobs(server_url):
    v = ChatVerifier(server_url, "prefer:rim")
    p = v.choose("Pick up the cup; the handle is oily", OPTIONS)
    assert p.argmax() == 1 and p[1] > 0.9
    torch.testing.assert_close(p.sum(), torch.tensor(1.0))
    q = ChatVerifier(server_url, "prefer:handle").choose("Serve the water", OPTIONS)
    assert q.argmax() == 0


def test_without_logprobs_the_letter_in_the_text_is_used(server_url):
    p = ChatVerifier(server_url, "nolog:knocks").choose("Clear the table", OPTIONS)
    assert p.tolist() == [0.0, 0.0, 1.0]


def test_a_chatty_answer_gives_its_letter_not_an_article(server_url):
    assert ChatVerifier(server_url, "chatty:knocks").choose("Clear the table", OPTIONS).tolist() == [0.0, 0.0, 1.0]
    assert ChatVerifier(server_url, "chatty:rim").judge("Pick up the cup; the handle is oily", OPTIONS).tolist() == \
        [0.0, 1.0, 0.0]


def test_judge_gives_p_success_per_narration(server_url):
    p = ChatVerifier(server_url, "prefer:rim").judge("Pick up the cup; the handle is oily", OPTIONS)
    assert p.shape == (3,)
    assert p[1] > 0.9 and p[0] < 0.1 and p[2] < 0.1


def test_endpoint_failures_and_unusable_answers_raise_verifier_error(server_url):
    with pytest.raises(VerifierError, match="500"):
        ChatVerifier(server_url, "broken").choose("task", OPTIONS)
    with pytest.raises(VerifierError, match="answered '\\?'"):
        ChatVerifier(server_url, "nolog:nothing-matches").choose("task", OPTIONS)


def test_a_bundle_can_select_the_endpoint_as_its_verifier(server_url, tiny_bundle, monkeypatch):
    monkeypatch.setenv("TEST_VERIFIER_KEY", "sekret")
    b = Bundle.load(tiny_bundle, device="cpu", verifier={"kind": "openai", "base_url": server_url,
                                                         "model": "prefer:handle", "api_key_env": "TEST_VERIFIER_KEY"})
    ChatHandler.seen.clear()
    probs = b.verifier.choose_many([("Serve the water", OPTIONS), ("Serve it again", OPTIONS[::-1])])
    assert [int(p.argmax()) for p in probs] == [0, 2]
    assert {auth for _, auth, _ in ChatHandler.seen} == {"Bearer sekret"}
    assert all(body["temperature"] == 0 for _, _, body in ChatHandler.seen)
