"""The optional-dependency checks: what `MissingDependencyError` says, and when it is raised."""

from __future__ import annotations

import pytest

from clutterscope.core import (
    ClutterscopeError,
    MissingDependencyError,
    is_installed,
    optional_dependency,
    require_installed,
)

ABSENT = "surely_not_installed_anywhere"


def test_the_message_names_the_feature_the_modules_and_the_extra():
    one = MissingDependencyError("the kmeans-ae detector", ["torch"], "ae")
    three = MissingDependencyError("the simulated cell", ["pybullet", "prosail", "earthlib"], "sim")
    broken = MissingDependencyError("the simulated cell", ["pybullet"], "sim", reason="bad ELF")

    assert str(one) == (
        "the kmeans-ae detector needs torch, which is not installed: pip install 'clutterscope[ae]'"
    )
    assert str(three) == (
        "the simulated cell needs pybullet, prosail and earthlib, which are not installed: "
        "pip install 'clutterscope[sim]'"
    )
    assert str(broken) == (
        "the simulated cell needs pybullet, which cannot be imported (bad ELF): "
        "pip install 'clutterscope[sim]'"
    )
    # Both families catch it: clutterscope's own errors, and code that expects an ImportError.
    assert isinstance(one, ClutterscopeError) and isinstance(one, ImportError)
    assert (one.name, one.modules, one.extra) == ("torch", ("torch",), "ae")


def test_require_installed_names_only_the_missing_modules_and_imports_nothing():
    assert is_installed("json") and not is_installed(ABSENT)
    require_installed(["json"], extra="x", feature="f")  # nothing missing: no error

    with pytest.raises(MissingDependencyError, match=rf"f needs {ABSENT}, which is not") as raised:
        require_installed(["json", ABSENT], extra="x", feature="f")
    assert raised.value.modules == (ABSENT,)


def test_optional_dependency_turns_import_errors_into_the_clear_one():
    with pytest.raises(MissingDependencyError) as raised:
        with optional_dependency("outer", extra="x", feature="f"):
            raise ModuleNotFoundError(f"No module named '{ABSENT}.sub'", name=f"{ABSENT}.sub")
    # A dependency of the wrapped package is named as itself (top level), not as the package.
    assert raised.value.modules == (ABSENT,)
    assert isinstance(raised.value.__cause__, ModuleNotFoundError)

    with pytest.raises(MissingDependencyError, match=r"f needs outer, which cannot be imported"):
        with optional_dependency("outer", extra="x", feature="f"):
            raise ImportError("undefined symbol: foo")

    with optional_dependency("json", extra="x", feature="f"):
        import json  # noqa: F401 -- an import that works passes through
