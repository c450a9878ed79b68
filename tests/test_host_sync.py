"""A training step of every method reads nothing back from the device (issue 23, part 4).

On a GPU each read (``item``, ``bool`` of a tensor, ``tolist``, ...) stalls the host until the
device catches up. The step is run on the CPU under a TorchFunctionMode that follows which
tensors would live on the device (the policy's, the teacher's and the method's tensors, the batch,
and everything computed from them) and fails on any such read of one. What it cannot see: reads
inside one op (``torch.linalg.eigh`` checks convergence on the device) and ``.to("cpu")``, which
on the CPU is indistinguishable from the gradient clipping's harmless ``.to(first_device)``.
"""

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten
from torch.utils.weak import WeakIdKeyDictionary

from spread.algos import method_names
from spread.training import run_training
from spread.training.trainer import Trainer

torch.set_num_threads(1)
Tensor = torch.Tensor
READS = {
    Tensor.item, Tensor.tolist, Tensor.__bool__, Tensor.__float__, Tensor.__int__, Tensor.__index__,
    Tensor.cpu, Tensor.numpy, Tensor.nonzero, torch.nonzero, Tensor.__repr__, Tensor.__format__,
    torch.masked_select, Tensor.masked_select, torch.unique, Tensor.unique,
}  # fmt: skip
INDEXING = {Tensor.__getitem__, Tensor.__setitem__}


class HostReadError(AssertionError):
    pass


class DeviceReadGuard(TorchFunctionMode):
    """Fails on a host read of a tensor that would be on the device (``on_device`` and its results)."""

    def __init__(self, on_device):
        super().__init__()
        self.on_device = WeakIdKeyDictionary()
        for tensor in on_device:
            self.on_device[tensor] = True

    def _is_device(self, values) -> bool:
        return any(isinstance(v, Tensor) and v in self.on_device for v in values)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        flat = tree_flatten((args, kwargs))[0]
        if func in READS and self._is_device(flat):
            raise HostReadError(f"{getattr(func, '__qualname__', func)} reads a device tensor back")
        if func in INDEXING and self._is_device(flat[:1]):  # a boolean mask index runs nonzero()
            index = args[1] if isinstance(args[1], tuple) else (args[1],)
            if any(isinstance(i, Tensor) and i.dtype == torch.bool for i in tree_flatten(index)[0]):
                raise HostReadError(f"{func.__qualname__} with a boolean mask reads the device back")
        out = func(*args, **kwargs)
        if self._is_device(flat):
            for value in tree_flatten(out)[0]:
                if isinstance(value, Tensor):
                    self.on_device[value] = True
        return out


def device_tensors(trainer, batch) -> list:
    """What would live on the device: the policy's, the batch's and every part's tensors."""
    tensors = [*trainer.policy.parameters(), *trainer.policy.buffers(), *batch.values()]
    for part in trainer.method.parts:
        for value in vars(part).values():
            if isinstance(value, torch.nn.Module):
                tensors += [*value.parameters(), *value.buffers()]
            elif isinstance(value, Tensor):
                tensors.append(value)
            elif isinstance(value, dict):
                tensors += [v for v in value.values() if isinstance(v, Tensor)]
    return tensors


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demos")


@pytest.mark.parametrize("algo", method_names())
def test_a_training_step_reads_nothing_back_from_the_device(algo, demo_dir, tmp_path, monkeypatch):
    step, guarded = Trainer.train_step, []

    def guarded_step(self, batch, *args, **kwargs):
        if self.ctx.stage == 0 and not self.method.joint_all_tasks:
            return step(self, batch, *args, **kwargs)  # the second stage has every part at work
        with DeviceReadGuard(device_tensors(self, batch)):
            out = step(self, batch, *args, **kwargs)
        guarded.append(sorted(out[0]))
        return out

    monkeypatch.setattr(Trainer, "train_step", guarded_step)
    # sync_every beyond the run: the loss sums and the NaN guard are read at the epoch's end only
    run_training(
        "tabletop_object",
        algo,
        0,
        tmp_path / algo,
        "smoke",
        [f"data.demo_dir={demo_dir}", "device.sync_every=1000"],
    )
    assert guarded, "no step ran under the guard"


def test_the_guard_catches_a_read(demo_dir):
    x = torch.ones(3)
    with DeviceReadGuard([x]):
        y = x * 2
        torch.ones(2).sum().item()  # not on the device: allowed
        with pytest.raises(HostReadError, match="item"):
            y.sum().item()
        with pytest.raises(HostReadError, match="__bool__"):
            bool((y > 1).all())
        with pytest.raises(HostReadError, match="boolean mask"):
            y[y > 1] = 0


def test_a_deferred_guard_names_the_first_bad_step_and_keeps_the_checkpoint(demo_dir, tmp_path, monkeypatch):
    """Read back only at the epoch's end, a NaN from step 0 on is still reported at step 0."""
    from spread.algos.parts import OnlineEWC
    from spread.training.checkpoint import CheckpointStore
    from spread.training.guards import NonFiniteLossError

    monkeypatch.setattr(
        OnlineEWC, "loss_terms", lambda self, batch, output, ctx: {"ewc": torch.tensor(float("nan"))}
    )
    out = tmp_path / "nan"
    with pytest.raises(NonFiniteLossError, match=r"loss term 'ewc' is nan at step 0 \(stage 0"):
        run_training(
            "tabletop_object", "ewc", 0, out, "smoke", [f"data.demo_dir={demo_dir}", "device.sync_every=1000"]
        )
    _, state = CheckpointStore(out / "checkpoints").load_latest()
    assert state["progress"]["epoch"] == 0  # the epoch-0 checkpoint; the bad epoch wrote none
