"""/demonstrations: frames from concurrent clients land intact in a dataset that edge-train's loader reads."""
from __future__ import annotations

import base64
import csv
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from edgebc.runtime.actions import ACTIONS
from edgebc.runtime.dataset import COLUMNS, load_dataset
from edgebc.runtime.errors import DatasetError
from edgebc.serve.app import create_app
from edgebc.serve.recorder import DemoRecorder
from edgebc.testing.synthpaths import path_image


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


def test_concurrent_demonstrations_all_land_and_load(toy_bundle, tmp_path):
    rec = tmp_path / "rec"
    rng = np.random.default_rng(0)
    n_clients, per_client = 8, 12
    # Each frame's pixels encode who sent it, so a swapped or torn image/label pair would show.
    frames = {(c, k): path_image((c + k) % 4, rng) for c in range(n_clients) for k in range(per_client)}

    with TestClient(create_app(toy_bundle, record_dir=rec)) as client:
        def send(c: int) -> list[int]:
            codes = []
            for k in range(per_client):
                img, action = frames[(c, k)], ACTIONS[(c + k) % 4]
                if k % 2:  # half as JSON, half as a PNG body with query parameters
                    r = client.post("/demonstrations", json={"image_b64": base64.b64encode(_png(img)).decode(),
                                                             "action": action, "session_id": f"op{c}",
                                                             "episode_id": "e1", "step": k})
                else:
                    r = client.post("/demonstrations", content=_png(img), headers={"content-type": "image/png"},
                                    params={"action": action, "session_id": f"op{c}", "episode_id": "e1", "step": k})
                codes.append(r.status_code)
            return codes

        with ThreadPoolExecutor(n_clients) as pool:
            codes = [code for cs in pool.map(send, range(n_clients)) for code in cs]
    assert codes == [201] * (n_clients * per_client)

    ds = load_dataset(rec, progress=False)
    assert len(ds) == n_clients * per_client
    assert len(set(ds.files)) == len(ds)  # server-chosen names never collide
    assert not [p for p in (rec / "images").iterdir() if p.suffix != ".png"]  # no temp files left behind
    for i in range(len(ds)):
        c = int(ds.episodes[i].split("-")[0].removeprefix("op"))
        k = int(ds.context["step"][i])
        np.testing.assert_array_equal(ds.images[i], frames[(c, k)])
        assert ds.actions[i] == (c + k) % 4
    assert set(ds.episodes) == {f"op{c}-e1" for c in range(n_clients)}
    assert ds.meta["format"] == "edgebc.dataset"


def test_bad_demonstrations_refused_and_nothing_written(toy_bundle, tmp_path):
    rec = tmp_path / "rec"
    good = _png(path_image(1, np.random.default_rng(1)))
    with TestClient(create_app(toy_bundle, record_dir=rec)) as client:
        cases = [
            ({"action": "jump"}, good, 422, "unknown_action"),
            ({}, good, 422, "missing_action"),
            ({"action": "left", "session_id": "../../etc"}, good, 422, "invalid_request"),
            ({"action": "left", "episode_id": "a/b"}, good, 422, "invalid_request"),
            ({"action": "left"}, good[:50], 400, None),
            ({"action": "left"}, _png(np.zeros((10, 10), np.uint8)), 422, "wrong_size"),
        ]
        for params, body, status, code in cases:
            r = client.post("/demonstrations", content=body, params=params, headers={"content-type": "image/png"})
            assert r.status_code == status, (params, r.text)
            if code:
                assert r.json()["error"] == code
        r = client.post("/demonstrations", json={"image_b64": base64.b64encode(good).decode(), "action": "dance"})
        assert r.status_code == 422 and r.json()["error"] == "unknown_action"
        assert list((rec / "images").iterdir()) == []
        r = client.post(
            "/demonstrations", content=good, params={"action": "fwd"}, headers={"content-type": "image/png"}
        )
        assert r.status_code == 201 and r.json()["action"] == "forward" and r.json()["frames"] == 1
    ds = load_dataset(rec, progress=False)
    assert len(ds) == 1 and ds.actions.tolist() == [0] and ds.episodes.tolist() == ["teleop"]


def test_recorder_survives_restart_and_torn_tail(tmp_path):
    rec = tmp_path / "rec"
    img = path_image(2, np.random.default_rng(2))
    r1 = DemoRecorder(rec)
    r1.add(img, 2, session_id="s", episode_id="1", step=0)
    # A crash mid-append can leave a partial last line; the next start cuts it off rather than load_dataset failing.
    with open(rec / "labels.csv", "a") as f:
        f.write("images/half-writ")
    r2 = DemoRecorder(rec)
    assert r2.frames == 1
    r2.add(img, 3, session_id="s", episode_id="2", step=0)
    ds = load_dataset(rec, progress=False)
    assert ds.actions.tolist() == [2, 3]
    with open(rec / "labels.csv", newline="") as f:
        assert next(csv.reader(f)) == list(COLUMNS)


def test_recorder_refuses_another_image_size(tmp_path):
    DemoRecorder(tmp_path, meta={"image_spec": {"height": 64, "width": 64}})
    with pytest.raises(DatasetError, match="64x64"):
        DemoRecorder(tmp_path, meta={"image_spec": {"height": 96, "width": 96}})


def test_recorder_refuses_a_foreign_csv(tmp_path):
    (tmp_path / "labels.csv").write_text("a,b,c\n1,2,3\n")
    with pytest.raises(DatasetError, match="header"):
        DemoRecorder(tmp_path)


def test_recorded_demonstrations_train(toy_bundle, tmp_path):
    """A tiny edge-train run straight on the record dir (skipped until the trainer exists)."""
    bc_train = pytest.importorskip("edgebc.bc.train", reason="edgebc.bc trainer not built yet")
    rec = tmp_path / "rec"
    rng = np.random.default_rng(3)
    with TestClient(create_app(toy_bundle, record_dir=rec)) as client:
        for i in range(48):
            r = client.post(
                "/demonstrations",
                content=_png(path_image(i % 4, rng)),
                headers={"content-type": "image/png"},
                params={"action": ACTIONS[i % 4], "session_id": "op", "episode_id": str(i // 8), "step": i % 8},
            )
            assert r.status_code == 201
    result = bc_train.train(
        bc_train.TrainConfig(epochs=1, batch_size=16, threads=1), rec, tmp_path / "run", verbose=False
    )
    assert (tmp_path / "run").is_dir() and result is not None
