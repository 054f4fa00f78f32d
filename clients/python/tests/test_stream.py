"""Streams over the real WebSocket: states, commands answered by their
acks, a slow reader, asyncio, and a server restarted under a stream."""

from __future__ import annotations

import asyncio
import time

import pytest

from formation_client import Client, Disconnected, FormationError, Session, State
from conftest import Server, free_port, wait_for


def test_states_come_in_order_and_commands_return_their_tick(client: Client) -> None:
    s = client.create("paper-fig6-diamond", rate_hz=50, record=False)
    with s.stream(rate_hz=25) as live:
        assert live.status == "live" and live.description["session"]["id"] == s.id
        ticks = []
        for st in live:
            assert isinstance(st, State) and len(st.vehicles) == 4
            ticks.append(st.tick)
            if len(ticks) == 5:
                break
        assert ticks == sorted(ticks) and len(set(ticks)) == 5
        tick = live.go_to(12.5, -3.0)
        ack = live.send({"type": "add_obstacle", "obstacle": {"type": "circle", "center": {"x": 40, "y": 40}, "radius": 1}})
        assert ack.result["id"] >= 1 and ack.tick >= tick
        # Every state from that tick on reflects the command.
        later = wait_for(lambda: (lambda x: x if x.tick >= tick else None)(live.next(timeout=5)))
        assert later.leader.mode == {"mode": "go_to", "target": {"x": 12.5, "y": -3.0}}
        assert live.velocity(0.2, 0.1) > tick
        assert live.hold() > tick
        assert live.pause() and wait_for(lambda: s.info().status == "paused")
        assert live.resume() and wait_for(lambda: s.info().status == "running")
        live.update(gains={"k_vl": 0.03})
        assert s.gains()["k_vl"] == 0.03
        oid = ack.result["id"]
        live.move_obstacle(oid, 1, 1)
        live.replace_obstacle(oid, {"type": "circle", "center": {"x": 0, "y": 50}, "radius": 2})
        assert [o for o in s.obstacles() if o["id"] == oid][0]["radius"] == 2
        live.remove_obstacle(oid)
        assert oid not in [o["id"] for o in s.obstacles()]
        live.follow_path([(0, 0), (5, 5)], speed=0.5, looping=True)
        assert s.leader().mode["looping"] is True
        # A refused command raises the server's error and changes nothing.
        with pytest.raises(FormationError) as e:
            live.update(gains={"k_vl": -1})
        assert e.value.field == "gains.k_vl"
        assert s.gains()["k_vl"] == 0.03
        # Events are kept.
        kinds = {e["event"]["kind"] for e in live.events}
        assert {"obstacle_added", "obstacle_removed", "settings"} <= kinds, kinds
    assert live.status == "closed"
    with pytest.raises(Disconnected):
        live.hold()
    s.delete()


def test_a_slow_reader_gets_the_newest_state_and_the_count_it_missed(client: Client) -> None:
    s = client.create("paper-fig6-diamond", rate_hz=50, record=False)
    with s.stream(rate_hz=25) as live:
        first = live.next(timeout=5)
        time.sleep(1.0)
        now = s.info().tick
        st = live.next(timeout=5)
        assert st.skipped >= 15, st.skipped
        assert now - st.tick <= 4, (now, st.tick)
        assert live.next(timeout=5).skipped <= 2
        assert first.tick < st.tick
    s.delete()


def test_the_stream_ends_with_its_session(client: Client) -> None:
    s = client.create("paper-fig6-diamond", record=False)
    live = s.stream()
    live.next(timeout=5)
    s.delete()
    rest = list(live)  # ends, rather than waiting for ever
    assert live.status == "closed" and len(rest) < 30


def test_a_stream_of_no_session_is_refused(client: Client) -> None:
    with pytest.raises(FormationError) as e:
        Session(client, 999999).stream()
    assert e.value.status == 404


def test_asyncio(client: Client) -> None:
    s = client.create("paper-fig6-diamond", rate_hz=50, record=False)

    async def run():
        async with s.astream(rate_hz=25) as live:
            ticks = []
            async for st in live:
                ticks.append(st.tick)
                if len(ticks) == 4:
                    break
            tick = await live.go_to(1, 2)
            with pytest.raises(FormationError) as e:
                await live.update(rate_hz=-5)
            assert e.value.field == "rate_hz"
            st = await live.next()
            while st.tick < tick:
                st = await live.next()
            return ticks, tick, st

    ticks, tick, st = asyncio.run(run())
    assert ticks == sorted(ticks) and tick > ticks[-1]
    assert st.leader.mode == {"mode": "go_to", "target": {"x": 1.0, "y": 2.0}}
    s.delete()


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_a_restarted_server_is_reconnected_to_and_says_so(kind: str) -> None:
    port = free_port()
    first = Server(listen=f"127.0.0.1:{port}")
    statuses = []
    try:
        c = Client(first.url)
        s = c.create("paper-fig6-diamond", rate_hz=20, record=False)
        if kind == "sync":
            live = s.stream(rate_hz=10, on_status=lambda st, why: statuses.append(st))
            before = live.next(timeout=5)
            live.subscribe(rate_hz=4)
            first.stop()
            assert wait_for(lambda: live.status == "reconnecting", 10)
            with pytest.raises(Disconnected):
                live.hold()
            second = Server(listen=f"127.0.0.1:{port}")
            try:
                # The new server's session 1 (made here), picked up again.
                Client(second.url).create("paper-fig8b-triangle", record=False)
                after = wait_for(lambda: (lambda x: x if len(x.vehicles) == 6 else None)(live.next(timeout=10)), 20)
                assert after is not None and live.status == "live" and live.reconnects >= 1
                # Subscribed again as it last was.
                assert live.description["frame_rate_hz"] == 4
                assert live.hold() >= 0
            finally:
                live.close()
                second.stop()
            assert len(before.vehicles) == 4
        else:
            async def run():
                async with s.astream(rate_hz=10, on_status=lambda st, why: statuses.append(st)) as live:
                    await live.next()
                    first.stop()
                    while live.status != "reconnecting":
                        await asyncio.sleep(0.05)
                    second = Server(listen=f"127.0.0.1:{port}")
                    try:
                        Client(second.url).create("paper-fig8b-triangle", record=False)
                        st = await asyncio.wait_for(live.next(), 20)
                        while len(st.vehicles) != 6:
                            st = await asyncio.wait_for(live.next(), 20)
                        assert live.status == "live" and live.reconnects >= 1
                        await live.hold()
                    finally:
                        second.stop()

            asyncio.run(run())
        assert "reconnecting" in statuses and statuses[-1] in ("live", "closed") and statuses.count("live") >= 2, statuses
    finally:
        first.stop()


def test_a_session_gone_after_a_restart_is_given_up_on() -> None:
    port = free_port()
    first = Server(listen=f"127.0.0.1:{port}")
    second = None
    try:
        s = Client(first.url).create("paper-fig6-diamond", record=False)
        live = s.stream(rate_hz=10, give_up_after=1.5)
        live.next(timeout=5)
        first.stop()
        second = Server(listen=f"127.0.0.1:{port}")  # without the session
        # It keeps trying (the session might come back), then gives up, and says why.
        assert wait_for(lambda: live.status == "closed", 15), live.status
        assert live.reconnects >= 2
        with pytest.raises(Disconnected, match="gave up"):
            live.next(timeout=1)
    finally:
        first.stop()
        if second:
            second.stop()


def test_binary_frames_give_the_same_states_as_json(client: Client) -> None:
    # Links modelled, so that frames carry them too.
    s = client.create("paper-fig6-diamond", rate_hz=20, record=False,
                      params={"comm": {"loss": {"model": "bernoulli", "p": 0.3}, "delay_steps": {"min": 0, "max": 3}}})
    s.set_leader({"mode": "path", "waypoints": [{"x": 0, "y": 20}, {"x": 20, "y": 20}], "speed": 0.5, "looping": True})
    with s.stream(rate_hz=20, forces=True) as text, s.stream(rate_hz=20, forces=True, encoding="binary") as binary:
        assert binary.description["encoding"] == "binary" and text.description["encoding"] == "json"
        # Read both in turn, each keeping its newest, until five ticks came on both.
        texts, binaries, compared = {}, {}, 0
        deadline = time.monotonic() + 20
        while compared < 5 and time.monotonic() < deadline:
            a, b = text.next(timeout=5), binary.next(timeout=5)
            texts[a.tick], binaries[b.tick] = a, b
            for tick in sorted(set(texts) & set(binaries)):
                got, want = binaries.pop(tick), texts.pop(tick)
                assert got.leader.mode["mode"] == "path" and got.leader.mode["waypoints"], got.leader.mode
                assert got.links and any(link["from"] is None for link in got.links), got.links
                assert (got.vehicles, got.leader, got.metrics, got.forces, got.links, got.command_seq, got.sim_time) == (
                    want.vehicles, want.leader, want.metrics, want.forces, want.links, want.command_seq, want.sim_time)
                compared += 1
        assert compared == 5
        # A command on a binary stream is acked as on any other.
        assert binary.go_to(3.0, 4.0) > 0
        later = wait_for(lambda: (lambda x: x if x.leader.mode["mode"] == "go_to" else None)(binary.next(timeout=5)))
        assert later.leader.mode == {"mode": "go_to", "target": {"x": 3.0, "y": 4.0}}
        assert later.arrays().positions.shape == (4, 2)
    with pytest.raises(ValueError, match="encoding"):
        s.stream(encoding="msgpack")
    s.delete()
