"""The two halves of a round that both engines call: a trainer of one microgrid (what a Flower
client runs) uploads exactly what the whole in-process trainer uploads for that MG under
scheduled ties, and the server's work (:class:`fedrl.train.server.Server`) rejects malformed
uploads, counts them and completes the round."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fedrl.federation.aggregation import ClientReport
from fedrl.train.config import ConfigError, TrainConfig
from fedrl.train.loop import Trainer
from fedrl.train.server import Server, Upload, merge_row, server_row, tie_schedule

K = 12


def _js(d: dict) -> str:
    return json.dumps(d, sort_keys=True)          # NaN metrics compare equal as text


def _cfg(**kw) -> TrainConfig:
    return TrainConfig(rounds=1, episodes=1, ties="scheduled", env={"k_steps": K}, **kw)


def test_one_microgrid_s_trainer_uploads_what_the_whole_trainer_uploads(calibration30):
    cfg = _cfg(dp_sigma=0.01, dp_clip=0.5)
    whole = Trainer(cfg, calibration=calibration30)
    phi0 = whole.global_vec.copy()
    schedule = tie_schedule(cfg, 0)
    ref = whole.local_round(0, phi0, schedule)
    by_name = {u.name: u for u in ref.uploads}
    assert len(by_name) == 4
    for name in cfg.client_names():
        one = Trainer(cfg, calibration=calibration30, agents=(name,))
        assert [c.name for c in one.clients] == [name] and one.server is None
        got = one.local_round(0, phi0, schedule)
        (up,) = got.uploads
        assert up.update.tobytes() == by_name[name].update.tobytes(), name
        assert up.report == by_name[name].report
        assert _js(got.per[name]) == _js(ref.per[name]) and got.ppo[name] == ref.ppo[name]
        one.close()
    # a client-private number in the DP stream: other noise, the same clipped update below it
    private = Trainer(cfg, calibration=calibration30, agents=("mg_2",), dp_entropy=12345)
    up = private.local_round(0, phi0, schedule).uploads[0]
    assert up.update.tobytes() != by_name["mg_2"].update.tobytes()
    assert np.linalg.norm(up.update - by_name["mg_2"].update) < 10 * 0.01 * np.sqrt(up.update.size)
    private.close()
    whole.close()


def test_the_published_schedule_is_quasi_static_and_the_round_s_own():
    cfg = _cfg(tie_scale=0.4, tie_block=5)
    a, b = tie_schedule(cfg, 3), tie_schedule(cfg, 3)
    assert a.shape == (4, 4, K) and np.array_equal(a, b)
    assert not np.array_equal(a, tie_schedule(cfg, 4))
    assert np.all(np.abs(a) <= 0.4) and np.all(a[np.arange(4), np.arange(4)] == 0.0)
    for start in range(0, K, 5):                        # one level per block of 5 steps
        block = a[:, :, start:start + 5]
        assert np.all(block == block[:, :, :1])
    assert not np.array_equal(a[:, :, 0], a[:, :, 5])


def test_scheduled_options_are_checked():
    with pytest.raises(ConfigError, match="ties must be"):
        TrainConfig(ties="sometimes")
    with pytest.raises(ConfigError, match="training option ties"):
        TrainConfig(env={"ties": "scheduled"})
    with pytest.raises(ConfigError, match="tie_block"):
        TrainConfig(tie_block=0)
    # a coupled run does not use the tie schedule's settings: they do not change its key
    assert TrainConfig().key() == TrainConfig(tie_scale=0.9).key() != _cfg().key()


def _upload(i: int, update, reward=1.0, quality=0.5) -> Upload:
    return Upload(i, f"mg_{i + 1}", update, ClientReport(reward=reward, quality=quality,
                                                         n_samples=48.0))


def test_the_server_rejects_malformed_uploads_and_completes_the_round():
    cfg = TrainConfig(aggregator="fedavg")
    server = Server(cfg, np.zeros(6, np.float32))
    good = [np.full(6, v, np.float32) for v in (0.1, 0.3)]
    uploads = [_upload(0, good[0]), _upload(1, np.full(6, np.nan, np.float32)),
               _upload(2, np.zeros(5, np.float32)), _upload(3, good[1])]
    agg = server.federate(0, uploads, absent={})
    assert set(agg["rejected"]) == {"1", "2"}
    assert "non-finite" in agg["rejected"]["1"] and "shape" in agg["rejected"]["2"]
    assert agg["weights"][1] == agg["weights"][2] == 0.0
    assert server.global_vec == pytest.approx(np.full(6, 0.2), abs=1e-7)
    # nothing usable: the round is recorded, the encoder stays
    before = server.global_vec.copy()
    agg = server.federate(1, [_upload(0, None), _upload(1, np.full(6, np.inf, np.float32))],
                          absent={"mg_3": "no reply within 5 s"})
    assert "error" in agg and agg["absent"] == {"mg_3": "no reply within 5 s"}
    assert np.array_equal(server.global_vec, before)
    # a row of the server's knowledge merged with the clients' own records
    row = merge_row(server_row(1, agg, None, {"wall_s": 1.0}),
                    {"mg_1": {"eta_q": 0.5, "fpr": 0.1}}, {"mg_1": {"loss": 0.0}})
    assert row["clients"]["mg_1"]["weight"] == 0.0 and row["mean"]["mean_fpr"] == 0.1
