"""The tasker's trial journal (services/tasker/journal.py): the open trial on disk, the record a
dead tasker's trial gets from the next one, and journals that must be refused without harm."""

from __future__ import annotations

import json
import signal
import time

import pytest

from handover.services.tasker.journal import OUTCOME, JournalError, OpenTrial, TrialJournal, cut_off_record, open_trial, parse
from handover.services.tasker.trial import Trial
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.messages import TrialBacklog, TrialRecord, TrialsQuery
from tests.conftest import free_port, loopback_settings, start_service


def _trial() -> Trial:
    t = Trial("trial-abc-3", "ours", started=100.0)
    t.follow_started(101.0)
    t.follow_reached(102.0)
    t.follow_started(103.0)
    t.grasp_started(103.5)
    t.plan_requests = 3
    t.backoffs = 1
    t.ticks = 42
    return t


def _entry(**kw) -> OpenTrial:
    return open_trial(_trial(), 104.5, cell="c1", method="ours", scenario="present", started_ns=7_000_000_000, pid=4242, **kw)


def test_an_open_trial_becomes_an_interrupted_record_with_its_metrics_so_far():
    e = _entry()
    assert (e.trial_id, e.duration_s, e.execution_s, e.plans_followed, e.plans_reached, e.replans) == \
        ("trial-abc-3", 4.5, 3.5, 2, 1, 2)
    rec = cut_off_record(e, stamp_ns=9)
    assert isinstance(rec, TrialRecord) and rec.outcome == OUTCOME == "interrupted"
    assert (rec.trial_id, rec.cell, rec.method, rec.scenario, rec.stamp_ns) == ("trial-abc-3", "c1", "ours", "present", 9)
    assert rec.planning_success_rate == 0.5 and rec.grasp_success_rate == 0.0 and rec.action_execution_s is None
    assert rec.trial_duration_s == 4.5 and rec.total_execution_s == 3.5 and rec.backoffs == 1 and rec.ticks == 42
    # what a finished trial's record would have said of the same counters, but the outcome
    same = _trial().record(104.5, "aborted", 9, "c1", "ours", "present")
    assert rec.model_dump(exclude={"outcome"}) == same.model_dump(exclude={"outcome"})


@pytest.mark.parametrize("data, why", [
    (b"", "not JSON"),
    (b'{"version": 1, "cell": "c1"', "not JSON"),
    (b"\xff\xfe", "not JSON"),
    (b"[1, 2]", "a JSON list, not an object"),
    (b'{"version": 2}', "journal version 2, this tasker reads 1"),
    (json.dumps({**json.loads(_entry().model_dump_json()), "method": "magic"}).encode(), "method"),
    (json.dumps({**json.loads(_entry().model_dump_json()), "duration_s": -1}).encode(), "duration_s"),
    (json.dumps({**json.loads(_entry().model_dump_json()), "extra": 1}).encode(), "extra"),
    (json.dumps({**json.loads(_entry().model_dump_json()), "cell": "c2"}).encode(), "written for cell 'c2', this tasker serves 'c1'"),
    (b" " * 70_000, "more than a journal's"),
])
def test_a_bad_journal_is_refused_with_its_name_and_why(data, why):
    with pytest.raises(JournalError) as err:
        parse(data, "/state/tasker-c1.trial.json", "c1")
    assert str(err.value).startswith("/state/tasker-c1.trial.json: ") and why in str(err.value), str(err.value)
    assert parse(_entry().model_dump_json().encode(), "x", "c1") == _entry()


def test_the_journal_is_written_on_changes_and_every_period_and_removed_with_the_record(tmp_path):
    now = [0.0]
    j = TrialJournal(tmp_path / "runs" / "tasker-c1.trial.json", "c1", period_s=1.0, clock=lambda: now[0])
    assert j.load() is None  # no journal: nothing to recover
    e = _entry()
    j.keep(e)
    assert j.writes == 1 and j.load() == e and j.status == str(j.path)
    j.keep(e.model_copy(update={"duration_s": 4.6, "ticks": 43}))  # only time moved, 0 s after: not written
    assert j.writes == 1
    now[0] = 0.2
    j.keep(e.model_copy(update={"grasp_attempts": 2}))  # a counter changed: written at once
    assert j.writes == 2 and j.load().grasp_attempts == 2
    now[0] = 1.3
    j.keep(e.model_copy(update={"grasp_attempts": 2, "duration_s": 5.8}))  # a period since: written for its duration
    assert j.writes == 3 and j.load().duration_s == 5.8
    assert [p.name for p in j.path.parent.iterdir()] == [j.path.name]  # no temporary file left behind
    j.keep(None)  # the trial's record is out
    assert not j.path.exists() and j.load() is None


def test_a_journal_that_cannot_be_written_is_off_with_the_reason_and_never_raises(tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the folder should be")
    j = TrialJournal(blocker / "tasker-c1.trial.json", "c1")
    j.keep(_entry())
    assert j.writes == 0 and j.status.startswith(f"off (cannot write {blocker / 'tasker-c1.trial.json'}: ")
    j.keep(None)  # nothing was written: nothing to remove, no error


def test_a_refused_journal_is_set_aside_for_a_person_to_read(tmp_path):
    path = tmp_path / "tasker-c1.trial.json"
    path.write_text("{half a journal")
    j = TrialJournal(path, "c1")
    with pytest.raises(JournalError, match=str(path)):
        j.load()
    assert not path.exists() and path.with_name(path.name + ".refused").read_text() == "{half a journal"
    assert j.load() is None  # the next start finds nothing


def _tasker(cell, journal):
    """A tasker process on ``journal``, joined to a test bus that collects its records on
    ``trial`` and its heartbeats: (bus, records, status by service, process)."""
    port = free_port()
    bus = Bus(loopback_settings(listen=port, cell=cell), "test")
    records, status = [], {}
    bus.subscribe(topics.TRIAL, records.append)
    bus.subscribe(topics.STATUS, lambda s: status.__setitem__(s.service, s), service="tasker")
    proc = start_service("tasker", cell, free_port(), HANDOVER_TASKER__JOURNAL_FILE=str(journal),
                         HANDOVER_BUS__CONNECT=f'["tcp/127.0.0.1:{port}"]')
    return bus, records, status, proc


def test_a_restarted_tasker_publishes_the_dead_ones_trial_and_clears_the_journal(cell, tmp_path):
    """The shell: a journal left by a dead tasker is published once on ``trial`` as interrupted,
    answers tasker/trials, and is removed; the heartbeat counts it."""
    journal = tmp_path / "tasker.trial.json"
    entry = open_trial(_trial(), 104.5, cell=cell, method="simple", scenario="present", started_ns=7_000_000_000, pid=4242)
    journal.write_text(entry.model_dump_json())
    bus, records, status, proc = _tasker(cell, journal)
    try:
        assert wait_for(lambda: records, 30), "the dead tasker's trial was never published"
        time.sleep(0.5)
        assert len(records) == 1, records
        rec = records[0]
        assert (rec.trial_id, rec.outcome, rec.method, rec.scenario, rec.trial_duration_s) == \
            ("trial-abc-3", "interrupted", "simple", "present", 4.5)
        backlog = bus.query(topics.TRIALS, TrialsQuery(stamp_ns=0, cell=cell), timeout=5)
        assert isinstance(backlog, TrialBacklog) and [r.trial_id for r in backlog.records] == ["trial-abc-3"]
        assert wait_for(lambda: not journal.exists(), 5), "the journal outlived its record"
        assert wait_for(lambda: "tasker" in status and status["tasker"].detail.get("trials_recovered") == 1, 10)
        assert status["tasker"].detail["journal"] == str(journal) and status["tasker"].detail["journal_refused"] is None
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        bus.close()


def test_a_corrupt_journal_is_refused_and_the_tasker_runs_on(cell, tmp_path):
    journal = tmp_path / "tasker.trial.json"
    journal.write_text('{"version": 1, "trial_id": ')
    bus, records, status, proc = _tasker(cell, journal)
    try:
        assert wait_for(lambda: "tasker" in status, 30)
        refused = status["tasker"].detail["journal_refused"]
        assert refused.startswith(f"{journal}: not JSON"), refused
        assert status["tasker"].decode_errors == {} and "not JSON" in (status["tasker"].last_error or "")
        assert journal.with_name(journal.name + ".refused").exists() and not journal.exists()
        time.sleep(2.5)  # past the wait for a recovered record: none comes
        assert records == [] and proc.poll() is None
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        bus.close()
