"""Every library call against a real server, checked through the API."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation_client import Client, FormationError, SessionInfo, State, sweep
from conftest import wait_for


def test_the_server_its_presets_and_the_token_role(client: Client) -> None:
    h = client.health()
    assert h.status == "ok" and h.version
    assert client.auth() == {"role": "admin", "tokens_required": False}
    names = [p.name for p in client.presets()]
    assert "paper-fig6-diamond" in names and "paper-fig10-passage" in names
    spec = client.preset("paper-fig6-diamond")
    assert len(spec["vehicles"]) == 4 and len(spec["formation"]["vehicles"]) == 4


def test_sessions_from_a_preset_or_a_spec_listed_changed_and_deleted(client: Client) -> None:
    s = client.create("paper-fig6-diamond", seed=7, rate_hz=20, real_time_factor=2, paused=True, record=False, name="mine")
    info = s.info()
    assert isinstance(info, SessionInfo)
    assert (info.status, info.rate_hz, info.real_time_factor, info.name, info.preset) == ("paused", 20.0, 2.0, "mine", "paper-fig6-diamond")
    spec = client.preset("paper-fig6-diamond")
    spec["vehicles"] = spec["vehicles"][:3]
    spec["formation"]["vehicles"] = spec["formation"]["vehicles"][:3]
    for v in spec["formation"]["vehicles"]:
        v["neighbours"] = [n for n in v.get("neighbours", []) if n["index"] < 3]
    t = client.create(spec=spec, paused=True, record=False)
    assert t.info().vehicles == 3
    assert {s.id, t.id} <= {x.id for x in client.sessions()}
    assert client.session(s.id).id == s.id
    after = s.update(rate_hz=10, name="renamed")
    assert (after.rate_hz, after.name) == (10.0, "renamed")
    s.set_gains(k_vl=0.02, rotation=False)
    g = s.gains()
    assert (g["k_vl"], g["rotation"]) == (0.02, False)
    s.delete()
    client.delete(t.id)
    with pytest.raises(FormationError) as e:
        s.info()
    assert (e.value.status, e.value.code) == (404, "session_not_found")
    with pytest.raises(FormationError):
        client.session(t.id)


def test_bad_input_is_an_exception_naming_the_field(client: Client) -> None:
    cases = [
        (lambda: client.create("paper-fig6-diamond", rate_hz=-1), "rate_hz"),
        (lambda: client.create("no-such-preset"), "preset"),
        (lambda: client.create("paper-fig6-diamond", params={"gains": {"k_vl": "fast"}}), "params.gains.k_vl"),
    ]
    s = client.create("paper-fig6-diamond", paused=True, record=False)
    cases += [
        (lambda: s.set_gains(k_vl=-1), "gains.k_vl"),
        (lambda: s.set_gains(vehicle_repulsion=True, vehicle_range=-1), "gains.vehicle_range"),
        (lambda: s.add_circle(0, 0, -2), "radius"),
        (lambda: s.follow_path([], speed=1), "waypoints"),
        (lambda: s.go_to(math.inf, 0), "target.x"),
    ]
    for call, field in cases:
        with pytest.raises(FormationError) as e:
            call()
        assert e.value.field is not None and field in e.value.field, (field, e.value)
        # (0: refused here before sending, as JSON cannot carry it.)
        assert (e.value.status == 0 or 400 <= e.value.status < 500) and e.value.message, e.value
        assert field in str(e.value)
    s.resume()
    with pytest.raises(FormationError) as e:
        s.advance(steps=1)
    assert e.value.status == 409, e.value
    with pytest.raises(ValueError):
        s.advance()
    s.delete()


def test_state_typed_and_as_arrays(client: Client) -> None:
    s = client.create("paper-fig10-passage", paused=True, record=False)
    st = s.state()
    assert isinstance(st, State) and len(st.vehicles) == 12 and st.tick == 0
    a = st.arrays()
    assert a.positions.shape == (12, 2) and a.headings.shape == (12,) and a.velocities.shape == (12, 2)
    assert np.allclose(a.positions, [[v.x, v.y] for v in st.vehicles])
    assert np.allclose(a.errors, [v.error for v in st.vehicles])
    assert np.allclose(a.handles, [[v.handle.x, v.handle.y] for v in st.vehicles])
    assert np.allclose(np.hypot(*a.velocities.T), [v.speed for v in st.vehicles])
    assert a.ok.all() and np.isnan(a.clearances).sum() == sum(v.clearance is None for v in st.vehicles)
    assert s.arrays().positions.shape == (12, 2)
    m = s.metrics()
    assert m.formation_error_max == pytest.approx(max(v.error for v in st.vehicles))
    s.delete()


def test_pause_resume_and_advance_by_steps_or_to_a_time(client: Client) -> None:
    s = client.create("paper-fig6-diamond", paused=True, record=False)
    r = s.advance(steps=25)
    assert (r.steps, r.tick) == (25, 25) and r.sim_time == pytest.approx(2.5)
    r = s.advance(until=10.0)
    assert r.tick == 100 and r.sim_time == pytest.approx(10.0)
    assert r.metrics.formation_error_max == pytest.approx(s.metrics().formation_error_max)
    assert s.resume().status == "running"
    assert wait_for(lambda: s.info().tick > 100)
    assert s.pause().status == "paused"
    s.delete()


def test_the_leader_modes(client: Client) -> None:
    s = client.create("paper-fig6-diamond", paused=True, record=False)
    s.go_to(20, 30, speed=0.5)
    assert s.leader().mode == {"mode": "go_to", "target": {"x": 20.0, "y": 30.0}, "speed": 0.5}
    s.follow_path([(0, 0), (10, 0), (10, 10)], speed=1.0, looping=True)
    m = s.leader().mode
    assert (m["mode"], len(m["waypoints"]), m["looping"]) == ("path", 3, True)
    tick = s.velocity(0.3, -0.2)
    assert tick == s.info().tick + 1 or tick >= s.info().tick
    assert s.leader().mode == {"mode": "velocity", "velocity": {"x": 0.3, "y": -0.2}}
    s.advance(steps=3)
    assert s.leader().velocity.x > 0
    s.hold()
    assert s.leader().mode == {"mode": "hold"}
    s.delete()


def test_obstacles_added_moved_replaced_removed(client: Client) -> None:
    s = client.create("paper-fig6-diamond", paused=True, record=False)
    before = len(s.obstacles())
    c = s.add_circle(5, 5, 1.5)
    r = s.add_rectangle(-5, 0, 2, 1, angle=0.3)
    p = s.add_polygon([(0, -10), (3, -10), (1.5, -7)])
    assert len(s.obstacles()) == before + 3
    moved = s.move_obstacle(c["id"], 1, -2)
    assert (moved["center"]["x"], moved["center"]["y"]) == (6.0, 3.0)
    new = s.replace_obstacle(r["id"], {"type": "circle", "center": {"x": -5, "y": 0}, "radius": 0.5})
    assert new["type"] == "circle" and new["id"] == r["id"]
    s.remove_obstacle(p["id"])
    ids = {o["id"] for o in s.obstacles()}
    assert c["id"] in ids and r["id"] in ids and p["id"] not in ids
    s.delete()


def test_a_trajectory_of_a_paused_session(client: Client) -> None:
    s = client.create("paper-fig6-diamond", seed=2, paused=True, record=False)
    t = s.trajectory(6.0)
    assert len(t) == 61 and t.positions.shape == (61, 4, 2) and t.errors.shape == (61, 4)
    assert np.all(np.diff(t.ticks) == 1) and t.times[-1] == pytest.approx(6.0)
    end = s.state()
    assert np.allclose(t.positions[-1], end.arrays().positions)
    assert t.error_max[-1] == pytest.approx(end.metrics.formation_error_max)
    assert t.error_max[-1] < t.error_max[0]
    coarse = s.trajectory(2.0, every=5)
    assert len(coarse) == 5 and np.all(np.diff(coarse.ticks) == 5)
    s.resume()
    with pytest.raises(ValueError, match="paused"):
        s.trajectory(1.0)
    s.delete()


def test_recordings_listed_downloaded_resumed_and_deleted(client: Client, tmp_path) -> None:
    s = client.create("paper-fig6-diamond", real_time_factor=50, record=True)
    wait_for(lambda: s.info().sim_time > 20)
    sid = s.id
    s.delete()
    rec = wait_for(lambda: next((r for r in client.recordings() if r.session == sid and r.state == "finished"), None))
    assert rec is not None, client.recordings()
    assert rec.size > 1000 and rec.duration_s and rec.duration_s > 10
    whole = client.download(rec.name, tmp_path / "whole.mcap", progress=False)
    data = whole.read_bytes()
    assert len(data) == rec.size and data[:8] == b"\x89MCAP0\r\n"
    # A download cut short is continued from where it stopped.
    part = tmp_path / "resumed.mcap.download"
    part.write_bytes(data[: len(data) // 3])
    resumed = client.download(rec.name, tmp_path / "resumed.mcap", progress=True)
    assert resumed.read_bytes() == data
    into_dir = client.download(rec.name, tmp_path, progress=False)
    assert into_dir == tmp_path / rec.name and into_dir.read_bytes() == data
    client.delete_recording(rec.name)
    assert rec.name not in [r.name for r in client.recordings()]
    with pytest.raises(FormationError) as e:
        client.download(rec.name, tmp_path / "gone.mcap", progress=False)
    assert e.value.status == 404


def test_a_token_is_sent_and_a_missing_one_refused() -> None:
    from conftest import Server

    srv = Server("--tokens", "operator:py-operator-0123456789")
    try:
        with pytest.raises(FormationError) as e:
            Client(srv.url, token="").sessions()
        assert e.value.status == 401
        with Client(srv.url, token="py-operator-0123456789") as c:
            assert c.auth()["role"] == "operator"
            assert c.sessions() == []
            with pytest.raises(FormationError) as e:
                c.create("paper-fig6-diamond")
            assert e.value.status == 403
    finally:
        srv.stop()


def test_the_vehicles_push_swept_on_and_off(client: Client) -> None:
    """The vehicles' push as a researcher would try it: the crossing preset with the
    vehicles' push on and off, side by side; only the run without it has
    contacts, and both settle."""
    r = sweep(client, "apart-crossing", vary={"vehicle_repulsion": [True, False]})
    by = {row["vehicle_repulsion"]: row for row in r.rows}
    assert by[True]["contacts"] == 0, by[True]
    assert by[False]["contacts"] > 0, by[False]
    for row in r.rows:
        assert row["final_error"] < 0.01 and row["settle_time"] is not None, row
    # And set on a running session like any gain.
    s = client.create("apart-crossing", paused=True, record=False)
    s.set_gains(vehicle_repulsion=False, k_vv=2.0)
    g = s.gains()
    assert (g["vehicle_repulsion"], g["k_vv"]) == (False, 2.0)
    s.delete()


def test_imperfect_links_wheels_and_failures(client: Client) -> None:
    """Beyond the paper: lossy, late links and saturating wheels on a
    running session, a vehicle made to fail and recover; refusals name the field."""
    s = client.create("paper-fig8b-triangle", paused=True, record=False, seed=3,
                      params={"sensing": {"neighbour_sigma": 0.02}})
    s.set_models(comm={"loss": {"model": "bernoulli", "p": 0.3}, "delay_steps": 5},
                 actuation={"max_wheel_speed": 0.6, "lag": 0.2})
    tick = s.fail(2, "silent")
    s.advance(steps=40)
    state = s.state()
    assert state.tick == tick + 39
    assert state.vehicles[2].status == "silent" and state.metrics.failing == 1
    assert all(link["state"] == "down" for link in state.links if link["from"] == 2)
    assert 0.5 < state.metrics.link_delivery_ratio < 0.9, state.metrics
    assert state.metrics.link_mean_age > 5
    for v in state.vehicles:
        assert max(abs(v.speed - v.omega * 0.25), abs(v.speed + v.omega * 0.25)) <= 0.6 + 1e-9
    s.fail(2, None)
    s.set_models(comm=None)
    s.advance(steps=1)
    after = s.state()
    # Neighbour noise keeps the links modelled, each up again.
    assert after.vehicles[2].status == "ok" and after.metrics.failures == 1
    assert all(link["state"] == "up" for link in after.links)
    with pytest.raises(FormationError) as e:
        s.set_models(comm={"loss": {"model": "bernoulli", "p": 1.5}})
    assert e.value.field == "comm.loss.p"
    with pytest.raises(FormationError) as e:
        s.set_models(actuation={"max_wheel_speed": 0})
    assert e.value.field == "actuation.max_wheel_speed"
    with pytest.raises(TypeError):
        s.set_models(wheels={})
    s.delete()


def test_an_experiment_returns_its_table_and_a_run_reopens_as_a_session(client: Client, tmp_path) -> None:
    """Two gains times three seeds as one experiment: a row per run in order,
    numpy (or pandas) columns, the spread per grid point, a plot, the CSV,
    and a run opened as a session ends where the run did."""
    e = client.experiment("paper-fig8b-triangle", vary={"params.gains.k_vl": [0.01, 0.04]}, seeds=3, until=20)
    assert e.info["status"] == "done" and len(e.rows) == 6
    assert [(r["values"]["params.gains.k_vl"], r["seed"]) for r in e.rows] == [(0.01, 1), (0.01, 2), (0.01, 3), (0.04, 1), (0.04, 2), (0.04, 3)]
    cols = e.columns()
    assert cols["final_error_max"].shape == (6,) and list(cols["seed"]) == [1, 2, 3, 1, 2, 3]
    table = e.table()
    assert len(table["run"]) == 6
    assert len(e.groups) == 2 and e.groups[0]["metrics"]["final_error_max"]["n"] == 3
    mean = sum(r["final_error_max"] for r in e.rows[:3]) / 3
    assert abs(e.groups[0]["metrics"]["final_error_max"]["mean"] - mean) < 1e-12
    e.plot(tmp_path / "k_vl.png")
    assert (tmp_path / "k_vl.png").stat().st_size > 10_000
    assert e.csv().splitlines()[0].startswith("run,params.gains.k_vl,seed,ended,ticks,")
    row = e.rows[4]
    s = e.session(4)
    r = s.advance(steps=row["ticks"])
    assert r.metrics.formation_error_max == row["final_error_max"] and r.metrics.formation_error_rms == row["final_error_rms"]
    s.delete()
    assert any(x["id"] == e.id for x in client.experiments())
    with pytest.raises(FormationError) as bad:
        client.experiment("paper-fig8b-triangle", vary={"params.gains.k_nope": [1]})
    assert bad.value.status == 422 and bad.value.field == "vary.params.gains.k_nope"


def test_a_past_state_a_seek_a_fork_and_both_side_by_side(client: Client) -> None:
    s = client.create("paper-fig10-passage", paused=True, rate_hz=50, record=False)
    s.advance(steps=1000)
    then = s.state()
    s.move_obstacle(1, 0.0, 3.0)
    s.advance(steps=1000)
    # Bit for bit the state the session had at tick 1000.
    assert s.state(tick=1000) == then
    h = s.history()
    assert (h.enabled, h.first_tick, h.last_tick) == (True, 0, 2000)
    assert [c["event"]["kind"] for c in h.commands] == ["advanced", "obstacle_moved", "advanced"]
    # A fork at 1000 without the move goes another way than the original.
    f = s.fork(1000, name="no move", obstacles={"move": [{"id": 1, "by": {"x": 0.0, "y": -3.0}}]})
    assert f.info().fork is not None and f.info().fork.parent == s.id
    f.advance(steps=1000)
    both = f.compare(s, every=250)
    assert list(both.ticks) == [1000, 1250, 1500, 1750, 2000]
    assert both.difference.shape == (5, 12)
    assert both.difference[0].max() == 0.0
    # Back to 1000: the move and the advance after it are dropped.
    r = s.seek(1000)
    assert (r.from_tick, r.to_tick, r.commands_dropped) == (2000, 1000, 2)
    assert s.state().vehicles == then.vehicles
    with pytest.raises(FormationError) as e:
        s.state(tick=5000)
    assert e.value.field == "tick"
