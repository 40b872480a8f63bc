"""Lazy TIFF reading: truncated files are a clear InputError, not a raw tifffile error."""

import numpy as np
import pytest
import tifffile

from xct2kg.errors import InputError
from xct2kg.stack import read_stack


@pytest.mark.parametrize("compression", [None, "zlib"])
def test_truncated_stack_is_an_input_error(tmp_path, compression, capsys):
    a = (np.random.default_rng(0).random((20, 32, 32)) * 60000).astype(np.uint16)
    good = tmp_path / "good.tif"
    tifffile.imwrite(good, a, imagej=True, compression=compression)
    s = read_stack(good)
    assert np.array_equal(np.asarray(s.data), a)
    bad = tmp_path / "bad.tif"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError, match="truncated"):
        read_stack(bad)
    assert capsys.readouterr().err == ""  # tifffile's own log lines are held back
