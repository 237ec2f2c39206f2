"""services.summary_book: summaries keyed by (node, instance), decoded from real encoded NodeSummaries."""

from services import keys, schema
from services.enums import NodeStatus
from services.summary_book import SummaryBook


def _summary(node, instance, controls=0, status=NodeStatus.OK):
    payload = schema.encode_summary("r", node, status, {keys.control("r"): controls} if controls else {},
                                    instance=instance, send_mono_ns=1, send_wall_ns=2)
    return schema.decode_summary(payload, run_id="r")


def test_each_instance_keeps_its_own_summary_and_the_counts_add_up():
    book = SummaryBook()
    book.add(_summary("controller", "a", controls=300))
    book.add(_summary("controller", "b", controls=200))      # a replica (or a restarted controller)
    book.add(_summary("plant", "p"))
    assert len(book) == 3 and book.published(keys.control("r")) == 500
    assert book.senders() == {("controller", "a"), ("controller", "b"), ("plant", "p")}
    assert book.nodes() == {"controller", "plant"} and book.has("plant") and not book.has("recorder")
    assert book.get("controller", "a").published == {keys.control("r"): 300}
    assert book.get("controller", "zzz") is None and book.get("recorder") is None
    book.add(_summary("controller", "a", controls=301, status=NodeStatus.PEER_LOST))   # the same instance again
    assert len(book) == 3 and book.published(keys.control("r")) == 501
    assert book.get("controller").instance == "a"            # the one filed last, of any instance
    assert book.latest()["controller"].status is NodeStatus.PEER_LOST
    assert book.waiting({("controller", "a"), ("controller", "c"), ("recorder", "x")}, skip=("recorder",)) \
        == {("controller", "c")}
    assert ("plant", "p") in book and ("plant", "q") not in book
    assert [s.node for s in SummaryBook(book)] == ["controller", "plant", "controller"]
