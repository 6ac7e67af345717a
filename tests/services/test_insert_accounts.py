"""The summary's account of inserts (services/launch/insert_accounts.py): every count exact, an
extra store never hidden in the acknowledged count."""
from services.launch.insert_accounts import InsertAccounts


def accounts(*statuses):
    a = InsertAccounts()
    for s in statuses:
        a.note(s)
    return a


def test_stored_beyond_what_was_heard_is_counted_apart_not_as_acknowledged():
    # The case of the review: 160 heard, 320 stored (an actor died between two polls).
    s = accounts({"writer_id": "w", "acked": 160}).summary({"w": {"sequences": 320}})
    assert (s["acknowledged"], s["stored"], s["lost"], s["stored_unheard"]) == (160, 320, 0, 160)


def test_heard_and_not_stored_is_lost_and_each_writer_counts_once():
    a = accounts({"writer_id": "w1", "acked": 4}, {"writer_id": "w1", "acked": 10, "resent": 2},
                 {"writer_id": "w1", "acked": 8},  # an older report arriving late: the account keeps 10
                 {"writer_id": "w2", "acked": 6})
    s = a.summary({"w1": {"sequences": 7, "gaps": 1}, "w2": {"sequences": 6}, "w3": {"sequences": 5}})
    assert s["per_writer"]["w1"] == {"acknowledged": 10, "stored": 7, "lost": 3, "stored_unheard": 0,
                                     "resent_requests": 2, "gaps": 1, "lost_durable_said": 0}
    assert s["per_writer"]["w3"]["stored_unheard"] == 5  # a writer the driver never heard from
    assert (s["acknowledged"], s["stored"], s["lost"], s["stored_unheard"], s["writers"]) == (16, 18, 3, 5, 3)
    assert s["acknowledged"] + s["stored_unheard"] == s["stored"] + s["lost"]


def test_what_a_writer_said_a_replay_lost_is_kept_beside_the_stored_count():
    # A replay restarted without its checkpoints: the writer counted 5 durable inserts gone.
    a = accounts({"writer_id": "w", "acked": 8, "lost_durable": 5}, {"writer_id": "w", "acked": 8})
    s = a.summary({"w": {"sequences": 3}})
    assert (s["lost"], s["lost_durable_said"]) == (5, 5)
