import os

# Two cores: keep thread pools small and explicit (two busy processes with two threads each collapse).
os.environ.setdefault("NUMBA_NUM_THREADS", "2")
os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("MUJOCO_GL", "egl")

from air_embodied.parallel import set_threads  # noqa: E402

set_threads(2)  # numba's kernels on both cores, torch's ops on one (as the command line runs)

from air_embodied.environment import setup_env  # noqa: E402

setup_env()  # MUJOCO_GL and, next to a checkout, MENAGERIE_ROOT=../shared/menagerie


from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """The CPU kernels, compiled once per session before the first test (in parallel
    processes on a fresh checkout, as a first run does, not one by one inside the first
    tests); a warm cache is only checked."""
    from air_embodied import precompile

    if precompile.cache_is_cold():
        precompile.precompile(2)


def _serve(args: list[str], what: str):
    """Yield the base URL of ``python -m air_embodied.agent.llm_server ARGS`` (one thread)."""
    from air_embodied.agent.llm_server import local_server

    try:
        with local_server(["--threads", "1", *args]) as url:
            yield url
    except RuntimeError as e:
        pytest.fail(f"the {what} server: {e}")


def _need_llm_extra():
    for mod, why in (("openai", "pip install -e '.[llm]'"), ("xllamacpp", "pip install -e '.[llm]'")):
        pytest.importorskip(mod, reason=f"the llm tests need {mod}: {why}")


def _serve_model(name: str):
    """Yield the base URL of the server with model ``name`` (``llm_server.MODELS``), or skip."""
    _need_llm_extra()
    from air_embodied.agent.llm_server import model_path

    try:
        model_path(name)
    except LookupError as e:
        pytest.skip(f"the llm tests need their model: {e}")
    yield from _serve(["--model", name], f"{name} llm")


@pytest.fixture(scope="session")
def llm_server():
    """A real llama.cpp server (xllamacpp) with SmolLM2-135M on 127.0.0.1 and a free port,
    one thread; yields its base URL and is stopped by PID."""
    yield from _serve_model("smollm2")


@pytest.fixture(scope="session")
def gemma_server():
    """The same server with Gemma 3 270M (the ``gemma`` extra)."""
    yield from _serve_model("gemma3-270m")


TINY_VLM = Path(__file__).parent / "data" / "tiny_vlm"


@pytest.fixture(scope="session")
def vlm_server():
    """The same server with the tiny random-weight vision-language model of
    tests/data/tiny_vlm (model + mmproj), served as ``tiny-vlm``."""
    _need_llm_extra()
    yield from _serve(
        [
            "--model",
            str(TINY_VLM / "tiny-vlm.gguf"),
            "--mmproj",
            str(TINY_VLM / "tiny-vlm-mmproj.gguf"),
            "--alias",
            "tiny-vlm",
            "--ctx",
            "4096",  # two images and the situation: the test is of the images' way, not of fitting 2k
        ],
        "vision llm",
    )


@pytest.fixture
def two_numba_threads():
    """For the tests that pin numba's pool at 2 threads: a skip, with the reason, where the
    environment caps the pool lower (NUMBA_NUM_THREADS set before the tests start)."""
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip(
            f"needs 2 numba threads; NUMBA_NUM_THREADS={numba.config.NUMBA_NUM_THREADS} in the environment caps "
            "the pool (unset it to run this test)"
        )
