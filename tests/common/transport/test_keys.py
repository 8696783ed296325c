"""The key expressions of common.transport.keys."""

from __future__ import annotations

import pytest

from common.transport.codec import WireError
from common.transport.keys import Keys


def test_keys():
    keys = Keys("exp1")
    assert keys.grids == "tandem/exp1/data/grids"
    assert keys.segments == "tandem/exp1/data/segments"
    assert keys.weights_notice("explorer") == "tandem/exp1/weights/explorer/notice"
    assert keys.weights_serve("discriminator") == "tandem/exp1/weights/discriminator/serve"
    assert keys.weights_version("explorer") == "tandem/exp1/weights/explorer/version"
    assert keys.buffer_sample == "tandem/exp1/buffer/sample"
    assert keys.buffer_segments == "tandem/exp1/buffer/segments"
    assert keys.metrics("actor", "3") == "tandem/exp1/metrics/actor/3"
    assert keys.alive("buffer", "0") == "tandem/exp1/alive/buffer/0"
    assert keys.control("phase") == "tandem/exp1/control/phase"
    assert keys.parse_alive("tandem/exp1/alive/actor/7") == ("actor", "7")
    assert keys.parse_alive("tandem/other/alive/actor/7") is None
    for bad in ("", "a/b", "a*", "$x", "a b"):
        with pytest.raises(WireError):
            Keys(bad)
    with pytest.raises(WireError, match="kind"):
        keys.weights_notice("critic")
    with pytest.raises(WireError):
        keys.alive("actor", "a/b")
