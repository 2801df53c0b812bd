"""bench/checkpoint_eval.py's verdict: a checkpoint ships only if it beats FPFH on the held-out
pairs and the relocalization queries without accepting more wrong poses (issue 22, item 4)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import checkpoint_eval  # noqa: E402  (bench/checkpoint_eval.py)

FPFH, CVSD = "fpfh", "cvsd (control)"


def _pair(method, rte, rre, confidence, pair="av2"):
    return {"pair": pair, "offset": 0, "kind": "random heading", "method": method, "rte": rte, "rre": rre,
            "confidence": confidence, "seconds": 1.0}


def _query(method, label, accepted, right, name="livox_avia_handheld"):
    return {"method": method, "set": name, "label": label, "query": 3, "accepted": accepted, "right": right,
            "confidence": 0.95 if accepted else 0.1, "seconds": 0.5, "rte": None, "rre": None}


def _document(pairs, queries):
    return {"rows": pairs, "relocalization": queries, "recipe": "product", "offsets": 1, "seed": 1,
            "cpu": "test", "flags": [], "command": "bench/checkpoint_eval.py", "checkpoints": {},
            "describe_s": {FPFH: 1.0, CVSD: 2.0}}


def test_the_tallies_count_right_results_and_wrong_acceptances_as_bench_relocalization_does():
    doc = _document(
        [_pair(FPFH, 0.2, 0.5, 0.99), _pair(FPFH, 1.5, 1.0, 0.95),    # right; neither right nor wrong (1-2 m)
         _pair(FPFH, 1.0, 0.5, 0.99),                                  # at 1 m exactly: not right (SR is strict)
         _pair(FPFH, 30.0, 90.0, 0.95), _pair(FPFH, 30.0, 90.0, 0.5)],  # wrong and confident; wrong, unsure
        [_query(FPFH, "positive", True, True), _query(FPFH, "positive", True, False),
         _query(FPFH, "outside", True, False), _query(FPFH, "negative", False, False),
         {"method": FPFH, "skipped": {"sequence": "HKU_MB", "why": "not given"}}])
    assert checkpoint_eval.tallies(doc)[FPFH] == {"pairs_right": 1, "pairs_wrong": 1, "reloc_right": 1, "reloc_wrong": 2}


def test_a_checkpoint_ships_only_when_it_beats_fpfh_on_both_parts():
    peer = [_pair(FPFH, 0.2, 0.5, 0.99), _pair(FPFH, 9.0, 40.0, 0.2)]
    peer_q = [_query(FPFH, "positive", True, True), _query(FPFH, "positive", False, True)]
    more_pairs = [_pair(CVSD, 0.2, 0.5, 0.99), _pair(CVSD, 0.3, 0.5, 0.99)]
    same_pairs = [_pair(CVSD, 0.2, 0.5, 0.99), _pair(CVSD, 9.0, 40.0, 0.2)]
    same_q = [_query(CVSD, "positive", True, True), _query(CVSD, "positive", False, True)]
    fewer_q = [_query(CVSD, "positive", False, True), _query(CVSD, "positive", False, True)]
    wrong_q = [_query(CVSD, "positive", True, True), _query(CVSD, "outside", True, False)]
    assert checkpoint_eval.ships(_document(peer + more_pairs, peer_q + same_q), CVSD)
    assert not checkpoint_eval.ships(_document(peer + same_pairs, peer_q + same_q), CVSD)      # a tie
    assert not checkpoint_eval.ships(_document(peer + more_pairs, peer_q + fewer_q), CVSD)     # worse at relocalizing
    assert not checkpoint_eval.ships(_document(peer + more_pairs, peer_q + wrong_q), CVSD)     # one more wrong pose
    assert not checkpoint_eval.ships(_document(peer + more_pairs, []), CVSD)                  # relocalization not run


def test_a_pairs_only_run_gives_no_verdict():
    doc = _document([_pair(FPFH, 0.2, 0.5, 0.99), _pair(CVSD, 0.2, 0.5, 0.99)], [])
    text = checkpoint_eval.render(doc, checkpoint_eval_success_rates())
    assert "relocalization not evaluated" in text and "**no verdict (pairs only)**" in text
    assert "| sequence |" not in text


def test_the_report_has_the_relocalization_table_and_the_verdict():
    doc = _document([_pair(FPFH, 0.2, 0.5, 0.99), _pair(CVSD, 9.0, 40.0, 0.95)],
                    [_query(FPFH, "positive", True, True), _query(FPFH, "edge", False, False),
                     _query(CVSD, "positive", True, False), _query(CVSD, "edge", False, False)])
    text = checkpoint_eval.render(doc, checkpoint_eval_success_rates())
    assert "| livox_avia_handheld | fpfh | 1 / 1 | 0 / 1 | 0 / 0 | 0 |" in text
    assert "| livox_avia_handheld | cvsd (control) | 0 / 1 | 0 / 1 | 0 / 0 | 1 |" in text
    assert "wrong 2 (fpfh 0): **does not ship**" in text


def checkpoint_eval_success_rates():
    from cvsd_model.eval.metrics import success_rates

    return success_rates
