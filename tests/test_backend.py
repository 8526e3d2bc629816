"""libLLVM discovery and variant selection."""

import pytest

from decaysim.core import backend


def test_environment_variable_wins(monkeypatch, tmp_path):
    library = tmp_path / "libLLVM-custom.so"
    library.write_bytes(b"")
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(library))
    assert backend.find_libllvm(()) == str(library)


def test_missing_environment_path_is_an_error(monkeypatch, tmp_path):
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(tmp_path / "nowhere.so"))
    with pytest.raises(backend.LLVMNotFoundError, match="does not exist"):
        backend.find_libllvm(())


def test_newest_supported_major_is_found(monkeypatch, tmp_path):
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    for name in ("libLLVM-15.so", "libLLVM-17.so.1", "libLLVM-18.so"):
        (tmp_path / name).write_bytes(b"")
    patterns = (str(tmp_path / "libLLVM-{major}*.so*"),)
    assert backend.find_libllvm(patterns) == str(tmp_path / "libLLVM-18.so")


def test_unsupported_llvm_names_the_apt_package(monkeypatch, tmp_path):
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    (tmp_path / "libLLVM-14.so").write_bytes(b"")
    with pytest.raises(backend.LLVMNotFoundError, match="apt-get install -y libllvm19"):
        backend.find_libllvm((str(tmp_path / "libLLVM-{major}*.so*"),))


def test_variant_is_selected():
    mi = backend.mitsuba("llvm_ad_rgb")
    assert mi.variant() == "llvm_ad_rgb"
    with pytest.raises(ValueError, match="unknown Mitsuba variant"):
        backend.mitsuba("not_a_variant")
