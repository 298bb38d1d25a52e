import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "default", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("default")


@pytest.hookimpl(trylast=True)  # after the terminal reporter is configured: it says the compile
def pytest_configure(config: pytest.Config) -> None:
    """Compile (the first run on a machine) or load the compiled control step before the
    tests, so that every controller of the suite runs it (not the pure-Python fallback
    while a background compilation runs) and results do not depend on timing. A cold
    cache is said in one line before the minutes of compiling, and the elapsed time
    after. Under pytest-xdist the controlling process compiles; its workers start after it
    and load the cache."""
    from flatvpc.control.compiled.jit import UNAVAILABLE

    if UNAVAILABLE is not None:
        return
    from flatvpc.control.compiled import compile_foreground, notice

    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is None:  # -p no:terminal, or an xdist worker: stderr
        compile_foreground(notice, live=False)
    else:
        compile_foreground(lambda line: reporter.write_line(f"flatvpc: {line}"), live=False)
