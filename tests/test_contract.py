"""The kernel contract (``kernels/contract.py``): every backend's implementation of every registered operation takes
the contract's parameters in order, every constant a backend keeps equals the contract's, and the contract imports
without Warp or Taichi.

The kernel modules are imported, never started (no ``wp.init`` / ``ti.init``): the signatures and constants are
plain Python attributes. A backend that cannot be imported fails under CI (``CI=true``) and skips elsewhere.
"""

import importlib
import inspect
import pkgutil
import subprocess
import sys

import pytest
from ibmgpu.kernels import contract

from ibmgpu import backends

from .scenes import unavailable

POSITIONAL = inspect.Parameter.POSITIONAL_OR_KEYWORD
KEYWORD = inspect.Parameter.KEYWORD_ONLY
CONTRACT_CONSTANTS = {name: value for name, value in vars(contract).items() if name.isupper()}


def kernel_module(backend: str, module: str):
    """``ibmgpu.kernels.<backend>.<module>``, imported without starting the backend."""
    try:
        return importlib.import_module(f"ibmgpu.kernels.{backend}.{module}")
    except ImportError as error:
        unavailable(f"the {backend} kernels cannot be imported here: {error}")


def implementation(operation: str, backend: str):
    return getattr(kernel_module(backend, contract.OPERATIONS[operation].module), operation)


@pytest.mark.parametrize("backend", backends.BACKENDS)
@pytest.mark.parametrize("operation", list(contract.OPERATIONS))
def test_implementation_takes_the_contract_parameters(operation, backend):
    spec = contract.OPERATIONS[operation]
    expected = [(name, POSITIONAL) for name in spec.parameters]
    expected += [(name, KEYWORD) for name in (*spec.keywords, contract.DEVICE)]
    found = [(p.name, p.kind) for p in inspect.signature(implementation(operation, backend)).parameters.values()]
    assert found == expected, f"{backend}.{spec.module}.{operation}"


@pytest.mark.parametrize("backend", backends.ACCELERATED_BACKENDS)
@pytest.mark.parametrize("operation", list(contract.OPERATIONS))
def test_defaults_match_the_reference(operation, backend):
    """Where a parameter has a default, every backend has the NumPy reference's."""

    def defaults(function):
        return {p.name: p.default for p in inspect.signature(function).parameters.values()}

    assert defaults(implementation(operation, backend)) == defaults(implementation(operation, "numpy"))


@pytest.mark.parametrize("backend", backends.BACKENDS)
def test_constants_a_backend_keeps_equal_the_contract(backend):
    """A backend either imports a contract constant or keeps a typed copy under the contract's name (Warp's float64
    ``wp.constant``); either way a backend's name that the contract defines must hold the contract's value."""
    package = importlib.import_module(f"ibmgpu.kernels.{backend}")
    checked = 0
    for info in pkgutil.iter_modules(package.__path__):
        module = kernel_module(backend, info.name)
        for name, value in vars(module).items():
            if name in CONTRACT_CONSTANTS:
                kept = getattr(value, "value", value)  # a Warp scalar (wp.float64) holds its Python number
                assert kept == CONTRACT_CONSTANTS[name], f"{module.__name__}.{name} = {kept!r}"
                checked += 1
    assert checked > 0


def test_contract_is_consistent():
    assert set(contract.COST_CODES.values()) == set(contract.TERMS) == {contract.SSD, contract.SAD, contract.NCC}
    state_rows = [contract.BEST, contract.LOWER, contract.UPPER, contract.LEFT, contract.RIGHT]
    assert sorted([*state_rows, contract.PREVIOUS, contract.PREFIX]) == list(range(contract.N_STATE))
    assert sorted(contract.TRIANGULATION_METHODS.values()) == [contract.LINEAR, contract.MIDPOINT, contract.NONLINEAR]
    assert sorted(contract.MODEL_KINDS.values()) == [contract.FUNDAMENTAL, contract.HOMOGRAPHY]
    assert len({contract.CARVED, contract.INSIDE, contract.AMBIGUOUS}) == 3
    verdicts = [contract.CARVES, contract.FULL, contract.NEUTRAL, contract.SEES]
    assert all(bit & (bit - 1) == 0 for bit in verdicts) and len(set(verdicts)) == 4  # distinct single bits


def test_contract_imports_without_warp_or_taichi():
    code = "import sys, ibmgpu.kernels.contract; print('warp' in sys.modules, 'taichi' in sys.modules)"
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert output.split() == ["False", "False"]
