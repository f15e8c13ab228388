"""Shared test helpers."""

import pytest


@pytest.fixture
def interrupt_call(monkeypatch):
    """``interrupt_call(module, name, n=2)``: the n-th call of ``module.name`` raises
    ``KeyboardInterrupt`` (an interrupted run); returns the call counter ``{"n": calls}``."""

    def install(module, name, n=2):
        real = getattr(module, name)
        calls = {"n": 0}

        def flaky(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] == n:
                raise KeyboardInterrupt
            return real(*args, **kwargs)

        monkeypatch.setattr(module, name, flaky)
        return calls

    return install
