"""The committed stubs are exactly what services/rpc/protos.py generates from proto/."""
import importlib

from services.rpc import protos


def test_committed_stubs_match_the_protos(tmp_path):
    written = protos.generate(tmp_path / "proto_gen")
    fresh = {p.relative_to(tmp_path / "proto_gen"): p.read_text() for p in written}
    committed = {p.relative_to(protos.OUT_DIR): p.read_text()
                 for p in protos.OUT_DIR.rglob("*") if p.suffix in (".py", ".pyi")}
    assert set(fresh) == set(committed), "stub files differ: run `python -m services.rpc.protos` and commit"
    stale = [str(path) for path in fresh if fresh[path] != committed[path]]
    assert not stale, f"stubs out of date with proto/: {stale}; run `python -m services.rpc.protos` and commit"


def test_every_proto_has_importable_stubs():
    names = [p.stem for p in protos.proto_files()]
    assert {"replay", "tensor"} <= set(names)
    for name in names:
        module = importlib.import_module(f"services.proto_gen.decadqn.v1.{name}_pb2")
        importlib.import_module(f"services.proto_gen.decadqn.v1.{name}_pb2_grpc")
        assert module.DESCRIPTOR.package == "decadqn.v1"


def test_imports_are_rewritten_to_the_package():
    text = (protos.OUT_DIR / "decadqn" / "v1" / "replay_pb2_grpc.py").read_text()
    assert "from services.proto_gen.decadqn.v1 import replay_pb2" in text
    assert "\nfrom decadqn" not in text
