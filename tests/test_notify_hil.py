"""Events that are never lost (issue 24): every job event reaches a real MQTT broker's subscriber
(Debian's mosquitto + mosquitto_sub) and a plain HTTP receiver that checks each HMAC itself, across a daemon
SIGKILL mid-print, a broker restart and a receiver that refuses deliveries for a while. The truth is the
daemon's own database, read with sqlite3: every event id from the job's queueing to its completion must
arrive, and a duplicate may only be the same id delivered again."""
from __future__ import annotations

import os
import signal
import time
from collections import Counter

import pytest
import yaml

from conftest import free_port, wait_until
from plant_util import Broker, Subscriber, WebhookReceiver, need_mosquitto, store_event_ids
from test_printer_hil import Sim, small_job
from test_recovery_hil import KEY, Api, _killpg, start_daemon, wait_job, wait_machine_at_rest
from helixhost.geometry.machine import Machine
from helixhost.host.store import JobStore

pytestmark = [pytest.mark.timeout(300), need_mosquitto()]
SECRET = "plant-secret-0123456789"


def _config(sim, tmp_path, port, broker, hook, **mqtt):
    d = sim.settings_dict(tmp_path / "data")
    d["server"].update(port=port, api_key=KEY)
    d["notify"] = {"webhooks": [{"name": "mes", "url": hook.url, "secret": SECRET, "timeout_s": 5}],
                   "mqtt": {"host": "127.0.0.1", "port": broker.port, "prefix": "plant", "replay_delay_s": 2,
                            **mqtt}}
    cfg = tmp_path / "helixhost.yaml"
    cfg.write_text(yaml.safe_dump(d))
    return cfg


def _job_ids(db, jid) -> list[int]:
    rows = store_event_ids(db)
    return [r[0] for r in rows if r[1] == jid]


def _assert_all_once_or_again(received_ids, want_ids, what):
    got = Counter(received_ids)
    missing = [i for i in want_ids if i not in got]
    assert not missing, f"{what}: events {missing} never arrived (got {sorted(got)})"


@pytest.mark.slow
def test_no_event_is_lost_across_a_daemon_kill_and_a_broker_restart(procs, tmp_path, request):
    mini = Machine.load("helix-mini")
    broker = Broker(procs, tmp_path)
    sub = Subscriber(procs, broker.port, "plant/+/events", tmp_path / "sub.txt")
    status_sub = Subscriber(procs, broker.port, "plant/+/status", tmp_path / "status.txt")
    hook = WebhookReceiver(SECRET)
    request.addfinalizer(hook.close)
    sim = Sim(procs, tmp_path / "rec", time_scale=4.0)
    port = free_port()
    cfg = _config(sim, tmp_path, port, broker, hook)
    daemon = start_daemon(procs, cfg, port, tmp_path / "daemon1.log")
    api = Api(port)
    wait_until(lambda: any('"online": true' in p for _, p in status_sub.messages()), 20,
               "the daemon's retained status never said online")
    scratch = JobStore(tmp_path / "scratch.db", files_dir=tmp_path / "scratch")
    small_job(scratch, tmp_path, mini, height_mm=3.0)
    scratch.close()
    name = api.upload("small.stl", (tmp_path / "small.stl").read_bytes())
    jid = api.call("POST", "/api/jobs", {"file": name})["job"]["id"]
    hook.fail_with = 503                       # the MES is down: the webhook backlog grows
    api.call("POST", f"/api/jobs/{jid}/start")
    L = mini.lines_per_rev
    wait_until(lambda: (api.call("GET", "/api/printer").get("last_fired") or -1) > L, 60, "printing did not start")
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(10)
    request.addfinalizer(lambda: _killpg(daemon.pid))
    # the broker goes down too, while the daemon is dead; the last will said offline first
    wait_until(lambda: any('"online": false' in p for _, p in status_sub.messages()), 30,
               "the broker never published the daemon's last will (offline)")
    broker.stop()
    wait_machine_at_rest(sim)
    broker.start()
    hook.fail_with = None                      # the MES is back
    daemon2 = start_daemon(procs, cfg, port, tmp_path / "daemon2.log")
    job = wait_job(api, jid, ("completed", "failed", "interrupted", "aborted"), 120, daemon2)
    assert job["state"] == "completed", job
    db = tmp_path / "data" / "helixhost.db"
    want = _job_ids(db, jid)
    kinds = [r[2] for r in store_event_ids(db) if r[1] == jid]
    assert "created" in kinds and len(want) >= 4, kinds
    wait_until(lambda: set(want) <= {e["id"] for e in sub.events()}, 60,
               lambda: f"MQTT: missing {sorted(set(want) - {e['id'] for e in sub.events()})}")
    wait_until(lambda: set(want) <= {e["id"] for e in hook.received}, 60,
               lambda: f"webhook: missing {sorted(set(want) - {e['id'] for e in hook.received})}")
    for what, evs in (("mqtt", sub.events()), ("webhook", hook.received)):
        _assert_all_once_or_again([e["id"] for e in evs], want, what)
        by_id = {}
        for e in evs:                          # a duplicate is the same event delivered again, byte for byte
            if e["id"] in by_id:
                a, b = dict(by_id[e["id"]]), dict(e)
                a.pop("_header_id", None), b.pop("_header_id", None)
                assert a == b, (what, a, b)
            by_id[e["id"]] = e
        names = [by_id[i]["event"] for i in want]
        assert names[0] == "job.queued" and "job.printing" in names and "job.completed" in names, (what, names)
        assert all(by_id[i]["job_id"] == jid for i in want), what
    assert hook.bad_signatures == 0
    assert all(e["_header_id"] == str(e["id"]) for e in hook.received)
    st = api.call("GET", "/api/notify")
    assert {t["target"] for t in st["targets"]} == {"webhook:mes", "mqtt"}, st
    assert all(t["backlog"] == 0 for t in st["targets"]), st


def test_a_bad_webhook_url_or_secret_is_refused_naming_the_key(tmp_path):
    from helixhost.config import ConfigError
    from helixhost.host.settings import Settings
    with pytest.raises(ConfigError, match=r"notify\.webhooks\[0\]\.secret.*at least 16"):
        Settings.from_dict({"notify": {"webhooks": [{"name": "a", "url": "http://127.0.0.1:1/", "secret": "short"}]}})
    with pytest.raises(ConfigError, match=r"notify\.webhooks\[0\]\.url"):
        Settings.from_dict({"notify": {"webhooks": [{"name": "a", "url": "ftp://x/", "secret": "x" * 16}]}})
    with pytest.raises(ConfigError, match=r"notify\.mqtt.*unknown key"):
        Settings.from_dict({"notify": {"mqtt": {"hots": "127.0.0.1"}}})
