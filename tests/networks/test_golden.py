"""Golden outputs of the shipped TorchScript modules on fixed inputs: the weights and the scripted code
that `prago run` loads give exactly what they gave when the card's numbers were measured."""

import json

import numpy as np
import pytest
import torch

from golden_inputs import GOLDEN, WEIGHTS, outputs, rago_inputs, refine_inputs
from prago_cli.networks.weights import load_modules, sha256

pytestmark = pytest.mark.skipif(not (WEIGHTS / "manifest.json").is_file(), reason="no weights committed")


@pytest.fixture(scope="module")
def golden():
    torch.set_num_threads(1)
    return outputs(load_modules(WEIGHTS)), dict(np.load(GOLDEN / "outputs.npz"))


def test_manifest_checksums_match_the_files():
    manifest = json.loads((WEIGHTS / "manifest.json").read_text())
    for name in ("refine", "rago"):
        entry = manifest["modules"][name]
        assert sha256(WEIGHTS / entry["file"]) == entry["sha256"]


def test_refine_golden_output(golden):
    got, want = golden
    np.testing.assert_allclose(got["refine_pose"], want["refine_pose"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got["refine_flip_logits"], want["refine_flip_logits"], rtol=1e-4, atol=1e-4)
    q = got["refine_pose"][:, :4]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)  # unit quaternions out


def test_rago_golden_output(golden):
    got, want = golden
    np.testing.assert_allclose(got["rago_nodes"], want["rago_nodes"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got["rago_edges"], want["rago_edges"], rtol=1e-4, atol=1e-5)
    R = got["rago_nodes"][-1]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-4)


def test_optimised_execution_agrees_with_the_interpreter(golden):
    """prago run skips TorchScript's optimising executor; three optimised calls give the same numbers."""
    got, _ = golden
    modules = load_modules(WEIGHTS)
    for _ in range(3):  # the profiling executor optimises after its first calls
        opt = outputs(modules, optimised=True)
    for k in got:
        np.testing.assert_allclose(opt[k], got[k], rtol=1e-4, atol=1e-4)


def test_golden_inputs_follow_the_contract():
    x = refine_inputs()
    assert x[0].shape == (8, 3) and x[2].shape[1] == 7 and x[5].shape[1] == 22
    e = rago_inputs()
    assert e[0].shape[0] == e[1].shape[0] == e[2].shape[0]
