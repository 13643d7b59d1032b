"""``use_backend`` is a context manager: a bare call changes nothing, and says so."""
import warnings

import pytest

import costformer
from costformer.backend import get_backend, use_backend


def test_a_bare_use_backend_call_warns_and_changes_nothing():
    with pytest.warns(UserWarning, match=r"never entered.*with costformer.use_backend\('reference'\).*set_backend"):
        costformer.use_backend("reference")
    assert get_backend() == "auto"


def test_with_nesting_reuse_and_decorator_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cm = use_backend("reference")
        with cm:
            assert get_backend() == "reference"
            with use_backend("triton"):
                assert get_backend() == "triton"
            with cm:
                assert get_backend() == "reference"
        assert get_backend() == "auto"

        @use_backend("reference")
        def inside():
            return get_backend()

        assert inside() == "reference" and get_backend() == "auto"
        del cm, inside
    with pytest.raises(ValueError, match="unknown costformer backend"):
        use_backend("bogus")
