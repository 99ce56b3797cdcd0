import pickle

import pytest
import torch

from tests.conftest import synthetic_batch
from vadv2.models.checkpoint import CHECKPOINT_SCHEMA, CheckpointError, load_checkpoint, save_checkpoint


def test_round_trip_gives_identical_outputs(tiny_model, tiny, tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", tiny_model, {"seed": 7, "metrics": {"val_loss": 1.0}})
    loaded, provenance = load_checkpoint(path)
    assert provenance["seed"] == 7 and "code_version" in provenance
    assert loaded.config == tiny
    batch = synthetic_batch(tiny, 2)
    with torch.no_grad():
        a, _ = tiny_model(batch["images"], batch["navi"], batch["ego_state"])
        b, _ = loaded(batch["images"], batch["navi"], batch["ego_state"])
    assert torch.equal(a.logits, b.logits)
    assert torch.equal(loaded.vocabulary, tiny_model.vocabulary)
    # The payload is plain data: weights-only loading accepts it.
    assert isinstance(torch.load(path, weights_only=True)["config"], str)


class Exploit:
    def __reduce__(self):
        return (print, ("pwned: arbitrary code ran during checkpoint load",))


def test_pickled_code_is_refused(tmp_path, capsys):
    path = tmp_path / "evil.pt"
    torch.save(
        {"format": "vadv2-checkpoint", "schema_version": CHECKPOINT_SCHEMA, "payload": Exploit()}, path
    )
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(path)
    assert "pwned" not in capsys.readouterr().out
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps(Exploit()))
    with pytest.raises(CheckpointError):
        load_checkpoint(raw)
    assert "pwned" not in capsys.readouterr().out


def test_wrong_files_give_clear_errors(tiny_model, tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="not a VADv2 checkpoint"):
        load_checkpoint(other)
    path = save_checkpoint(tmp_path / "m.pt", tiny_model)
    payload = torch.load(path, weights_only=True)
    payload["schema_version"] = CHECKPOINT_SCHEMA + 1
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="schema version"):
        load_checkpoint(path)


def test_damaged_or_altered_weights_are_refused(tiny_model, tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", tiny_model)
    load_checkpoint(path)  # the control: intact, it loads
    # Bytes overwritten in the middle of the file, where the tensors lie: torch does not check its
    # zip's CRCs, so without the checksum this loaded with one weight silently changed.
    raw = bytearray(path.read_bytes())
    middle = len(raw) // 2
    raw[middle : middle + 64] = bytes(64)
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError):
        load_checkpoint(damaged)
    payload = torch.load(path, weights_only=True)
    name = next(iter(payload["state_dict"]))
    payload["state_dict"][name] = payload["state_dict"][name] + 1
    torch.save(payload, tmp_path / "altered.pt")
    with pytest.raises(CheckpointError, match="do not match the checkpoint's checksum"):
        load_checkpoint(tmp_path / "altered.pt")
    # Written before the checksum existed: loads as before.
    del payload["tensors_sha256"]
    payload["state_dict"][name] = payload["state_dict"][name] - 1
    torch.save(payload, tmp_path / "old.pt")
    load_checkpoint(tmp_path / "old.pt")
