"""What the suite's own ``conftest.py`` promises about how the tests run (not product code)."""

from __future__ import annotations

import sys

import hypothesis.strategies
import pytest
from _pytest.assertion.rewrite import AssertionRewritingHook

import firmware_py.host_server
import host.client
import host.testing
import protocol.peer
import virtual_board.observer


def _rewritten(module: object) -> bool:
    return isinstance(getattr(module, "__loader__", None), AssertionRewritingHook)


def test_asserts_are_rewritten_in_the_tests_and_our_plugin_not_in_whole_plugin_packages() -> None:
    """pytest would rewrite every module of every distribution with a ``pytest11`` entry point
    (ours, hypothesis, xdist): ~180 modules parsed again by each pytest process. The conftest
    unmarks them; the tests' own asserts, and our plugin's, are still rewritten."""
    unmarked = set(sys.modules["conftest"]._UNMARKED_FOR_REWRITE)  # (tests/ is no package: prepend import mode)
    assert {"protocol", "firmware_py", "host", "virtual_board", "hypothesis"} <= unmarked, unmarked
    for module in (protocol.peer, firmware_py.host_server, virtual_board.observer, host.client,
                   hypothesis.strategies):
        assert not _rewritten(module), module.__name__
    assert _rewritten(sys.modules[__name__])  # this test file
    assert _rewritten(host.testing)  # the plugin (loaded before the conftest unmarked "host")
    hook = next(f for f in sys.meta_path if isinstance(f, AssertionRewritingHook))
    assert "host.testing" in hook._must_rewrite and "host" not in hook._must_rewrite


def test_a_failing_assert_in_a_test_still_explains_itself() -> None:
    with pytest.raises(AssertionError) as info:
        value = 41
        assert value + 1 == 43
    assert "assert (41 + 1) == 43" in str(info.value)  # the rewritten message, with the value
