"""The service gives `primitex track`'s answers: the same shot, keys and levels solved both ways agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cli_helpers import shot_track_argv, track_result
from service_helpers import Server, make_session, wait_idle

LEVELS = [64, 128]


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("consistency"), n_frames=4, resolution=(320, 180), albedo_size=256,
                     head_speed_deg=1.5, lighting="side-moving", progress=False, seed=4)


def _solved_by_the_service(shot, tmp_path: Path, name: str, more_keys: list[int] | None = None) -> dict:
    """The result JSON of a session solving `shot` on a real server (one worker), keyed at its first frame and
    at `more_keys` (the truth)."""
    srv = Server(tmp_path / "data", "--workers", "1", "--allow-root", str(shot.root))
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, shot, name)
            for k in more_keys or []:
                assert c.put(f"/v1/sessions/{sid}/keys/{k}", json=shot.truth_dict(k)).status_code == 200
            assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS}).status_code == 202
            events = wait_idle(c, sid)
            assert any(e["type"] == "solve.finished" for e in events), [e["type"] for e in events]
            return c.get(f"/v1/sessions/{sid}/result").json()
    finally:
        srv.stop()


def test_the_service_solves_what_primitex_track_solves(shot, tmp_path: Path) -> None:
    out = tmp_path / "track.json"
    by_cli = track_result(shot_track_argv(shot, LEVELS, out), out)
    by_service = _solved_by_the_service(shot, tmp_path, "consistency")
    assert sorted(by_service["frames"]) == sorted(by_cli["frames"])
    for f, params in by_cli["frames"].items():
        got = by_service["frames"][f]
        np.testing.assert_allclose([got[n] for n in by_cli["params"]], [params[n] for n in by_cli["params"]],
                                   rtol=0, atol=1e-9, err_msg=f"frame {f}")
    assert by_service.get("keys") == by_cli.get("keys")


@pytest.fixture(scope="module")
def between_keys_shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("consistency-both"), n_frames=7, resolution=(320, 180),
                     albedo_size=256, head_speed_deg=1.5, lighting="side-moving", progress=False, seed=6)


def test_with_a_second_process_for_backward_runs_both_still_agree(between_keys_shot, tmp_path: Path,
                                                                monkeypatch) -> None:
    """Keys at both ends, and every tracker (the CLI's, the service worker's) solving backward runs in its second
    process: the service's answers are still the CLI's to the bit, and the CLI's those of one process."""
    import json

    shot = between_keys_shot
    last = shot.frames[-1]
    last_key = tmp_path / "last.json"
    last_key.write_text(json.dumps(shot.truth_dict(last)))

    def cli(name: str) -> dict:
        out = tmp_path / f"{name}.json"
        return track_result(shot_track_argv(shot, LEVELS, out, "--key", f"{last}={last_key}"), out)

    in_one = cli("one")
    monkeypatch.setenv("PRIMITEX_BACKWARD_PROCESS", "1")
    by_cli = cli("two")
    by_service = _solved_by_the_service(shot, tmp_path, "consistency-both", more_keys=[last])
    names = by_cli["params"]
    assert sorted(by_service["frames"]) == sorted(by_cli["frames"]) == sorted(in_one["frames"])
    for f, params in by_cli["frames"].items():
        assert [by_service["frames"][f][n] for n in names] == [params[n] for n in names], f"frame {f}"
        assert [in_one["frames"][f][n] for n in names] == [params[n] for n in names], f"frame {f}"
