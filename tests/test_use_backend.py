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


def test_use_backend_is_per_thread_even_as_a_shared_decorator():
    """One decorated function called from two threads at once: each thread sees and restores its own
    backend."""
    import threading

    from costformer.backend import get_backend, set_backend, use_backend

    inside = threading.Barrier(2)
    seen, after = {}, {}

    @use_backend("reference")
    def work(name):
        seen[name] = get_backend()
        inside.wait(timeout=10)  # both threads inside the decorated call at once

    def thread(name, own):
        set_backend(own)
        work(name)
        after[name] = get_backend()

    a = threading.Thread(target=thread, args=("a", "triton"))
    b = threading.Thread(target=thread, args=("b", None))
    a.start(), b.start()
    a.join(), b.join()
    assert seen == {"a": "reference", "b": "reference"} and after == {"a": "triton", "b": "auto"}
