"""The bus CA and identity certificates (common.wire.certs): files, modes, names, chains, idempotence."""

from __future__ import annotations

import ipaddress
import json
import stat

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec

from common.wire import bus, certs

pytestmark = pytest.mark.timeout(60)
NAMES = ["router", "replay", "learner", "evaluator", "operator", "actor-0", "actor-1", "actor-2"]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs") / "bus"
    return out, certs.make_certs(out, 3, run="t1", ca_dir=certs.ca_key_dir(out))


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_every_identity_is_made_with_private_modes(made):
    out, ids = made
    assert sorted(ids) == sorted(NAMES)
    assert _mode(out) == 0o700
    assert _mode(out / "ca.pem") == 0o644 and not (out / "ca.key").exists()
    ca_key = certs.ca_key_dir(out) / "ca.key"
    assert _mode(ca_key) == 0o600 and _mode(ca_key.parent) == 0o700
    for name, ident in ids.items():
        assert ident.cert == out / f"{name}.pem" and ident.key == out / f"{name}.key" and ident.ca == out / "ca.pem"
        assert _mode(ident.key) == 0o600, name
        assert _mode(ident.cert) == 0o644, name
        assert isinstance(certs._read_key(ident.key), ec.EllipticCurvePrivateKey)
    assert not list(out.glob(".*.tmp"))
    assert ids["actor-1"].tls == bus.TlsFiles(ca=str(out / "ca.pem"), cert=str(out / "actor-1.pem"),
                                              key=str(out / "actor-1.key"))


def test_common_names_sans_and_chain(made):
    out, ids = made
    ca = _cert(out / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name, ident in ids.items():
        cert = _cert(ident.cert)
        assert certs.common_name(cert) == name
        certs.verify_cert(cert, ca, name)  # raises if the chain does not verify
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        days = (cert.not_valid_after_utc - cert.not_valid_before_utc).days
        assert 300 <= days <= 400
    sans = _cert(ids["router"].cert).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("127.0.0.1") in sans.get_values_for_type(x509.IPAddress)
    assert "localhost" in sans.get_values_for_type(x509.DNSName)
    with pytest.raises(certs.CertError, match="common name"):
        certs.verify_cert(_cert(ids["actor-0"].cert), ca, "operator")


def _usages(cert: x509.Certificate) -> set:
    return set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)


def test_only_the_router_is_a_server(made, tmp_path):
    """serverAuth and host names (SANs) for the router only; every other identity is a TLS client only."""
    from cryptography.x509.oid import ExtendedKeyUsageOID as EKU

    out, ids = made
    assert _usages(_cert(ids["router"].cert)) == {EKU.SERVER_AUTH}
    for name in NAMES[1:]:
        cert = _cert(ids[name].cert)
        assert _usages(cert) == {EKU.CLIENT_AUTH}, name
        with pytest.raises(x509.ExtensionNotFound):
            cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    # --host names go on the router's certificate alone
    hosted = certs.make_certs(tmp_path / "h", 1, hosts=["10.0.0.5", "router"])
    sans = _cert(hosted["router"].cert).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("10.0.0.5") in sans.get_values_for_type(x509.IPAddress)
    assert "router" in sans.get_values_for_type(x509.DNSName)
    with pytest.raises(x509.ExtensionNotFound):
        _cert(hosted["actor-0"].cert).extensions.get_extension_for_class(x509.SubjectAlternativeName)


def test_a_certificate_with_old_usages_is_remade(tmp_path):
    """Folders made before: every identity carried server and client usage and the loopback names. Those are
    remade on the next make_certs (an actor's key must stop being a router's), the CA kept."""
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID as EKU

    out = tmp_path / "c"
    certs.make_certs(out, 1, ca_dir=certs.ca_key_dir(out))
    ca_before = (out / "ca.pem").read_bytes()
    ca_cert, ca_key = _cert(out / "ca.pem"), certs._read_key(certs.ca_key_dir(out) / "ca.key")
    old = _cert(out / "actor-0.pem")
    builder = x509.CertificateBuilder().subject_name(old.subject).issuer_name(ca_cert.subject) \
        .public_key(old.public_key()).serial_number(x509.random_serial_number()) \
        .not_valid_before(old.not_valid_before_utc).not_valid_after(old.not_valid_after_utc) \
        .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False) \
        .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost")]), critical=False)
    (out / "actor-0.pem").unlink()
    (out / "actor-0.pem").write_bytes(builder.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM))
    certs.make_certs(out, 1, ca_dir=certs.ca_key_dir(out))
    assert (out / "ca.pem").read_bytes() == ca_before
    assert _usages(_cert(out / "actor-0.pem")) == {EKU.CLIENT_AUTH}


def test_a_second_ca_does_not_vouch_for_ours(made, tmp_path):
    out, ids = made
    other = certs.make_certs(tmp_path / "other", 1)
    other_ca = _cert(other["router"].ca)
    assert _cert(other["actor-0"].cert).subject == _cert(ids["actor-0"].cert).subject  # same CN ...
    with pytest.raises(certs.CertError):  # ... but not signed by our CA
        certs.verify_cert(_cert(other["actor-0"].cert), _cert(out / "ca.pem"))
    with pytest.raises(certs.CertError):
        certs.verify_cert(_cert(ids["actor-0"].cert), other_ca)


def test_second_run_keeps_files_adds_actors_and_force_remakes(tmp_path):
    out = tmp_path / "c"
    apart = certs.ca_key_dir(out)
    first = certs.make_certs(out, 1, ca_dir=apart)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    again = certs.make_certs(out, 2, ca_dir=apart)
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(again) == sorted([*first, "actor-1"])
    assert all(after[name] == data for name, data in before.items())  # nothing kept was rewritten
    assert "actor-1.pem" in after and "actor-1.key" in after
    certs.verify_cert(_cert(again["actor-1"].cert), _cert(out / "ca.pem"), "actor-1")

    (out / "learner.key").unlink()  # a broken pair is remade, the rest kept
    certs.make_certs(out, 2, ca_dir=apart)
    assert (out / "learner.pem").read_bytes() != before["learner.pem"]
    assert (out / "replay.pem").read_bytes() == before["replay.pem"]

    certs.make_certs(out, 2, force=True, ca_dir=apart)
    assert (out / "ca.pem").read_bytes() != before["ca.pem"]
    assert (out / "replay.key").read_bytes() != before["replay.key"]
    ca = _cert(out / "ca.pem")
    for name in ("router", "actor-1"):
        certs.verify_cert(_cert(out / f"{name}.pem"), ca, name)


def test_a_new_ca_remakes_every_identity(tmp_path):
    out = tmp_path / "c"
    certs.make_certs(out, 1)
    old_actor = (out / "actor-0.pem").read_bytes()
    (out / "ca.pem").unlink()
    certs.make_certs(out, 1)
    assert (out / "actor-0.pem").read_bytes() != old_actor
    certs.load_identity(out, "actor-0")  # signed by the new CA


def test_load_identity_names_what_is_wrong(made, tmp_path):
    out, ids = made
    assert certs.load_identity(out, "learner") == ids["learner"]
    with pytest.raises(certs.CertError, match=r"missing .*actor-9\.pem"):
        certs.load_identity(out, "actor-9")
    with pytest.raises(certs.CertError, match="missing"):
        certs.load_identity(tmp_path / "nowhere", "router")
    with pytest.raises(ValueError, match="identity"):
        certs.load_identity(out, "../ca")
    bad = tmp_path / "mixed"
    certs.make_certs(bad, 1)
    (bad / "actor-0.key").unlink()
    (bad / "actor-0.key").write_bytes((out / "actor-0.key").read_bytes())  # another pair's key
    with pytest.raises(certs.CertError, match="does not match"):
        certs.load_identity(bad, "actor-0")


def test_acl_file_and_loose_folder(tmp_path):
    out = tmp_path / "loose"
    out.mkdir(mode=0o755)
    out.chmod(0o755)
    certs.make_certs(out, ["a", "b"], run="r9")
    assert _mode(out) == 0o700
    acl = json.loads((out / "acl.json").read_text())
    assert acl == bus.acl_config("r9", ["a", "b"])
    assert {s["id"] for s in acl["subjects"]} >= {"actor-a", "actor-b", "operator"}


def test_certs_command_writes_keeps_and_prints_the_table(tmp_path):
    import typer
    from typer.testing import CliRunner

    from mac import certs_cmd

    app = typer.Typer()
    app.command()(certs_cmd.certs)
    runner = CliRunner()
    out = tmp_path / "c"
    first = runner.invoke(app, ["--out", str(out), "--actors", "2", "--run", "r1"])
    assert first.exit_code == 0, first.output
    assert "7 identities and the CA; wrote 16 file(s), kept 0" in first.output  # ca.key: in c-ca/, not in c/
    assert (tmp_path / "c-ca" / "ca.key").is_file()
    again = runner.invoke(app, ["--out", str(out), "-n", "2", "--run", "r1", "--table"])
    assert again.exit_code == 0, again.output
    assert "kept 8 certificate(s)" in again.output
    assert any(line.split()[:3] == ["mac/r1/control", "operator", "ingress"] for line in again.output.splitlines())
    assert runner.invoke(app, ["--out", str(out), "--table"]).exit_code != 0  # --table needs --run
    assert "--actors" in runner.invoke(app, ["--help"]).output


# ------------------------------------------------------------------------------------------ the CA key
def _private_keys_of_the_ca(folder, ca_pem) -> list:
    """Files under ``folder`` that hold the CA's private key."""
    from cryptography.hazmat.primitives import serialization

    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    ca_pub = _cert(ca_pem).public_key().public_bytes(*fmt)
    found = []
    for p in folder.rglob("*"):
        try:
            key = serialization.load_pem_private_key(p.read_bytes(), password=None)
        except (ValueError, TypeError, OSError):
            continue
        if key.public_key().public_bytes(*fmt) == ca_pub:
            found.append(p)
    return found


def test_the_ca_key_is_kept_apart_from_the_identities_folder(tmp_path):
    """What services are given (the identities' folder, mounted whole into every compose container) holds no
    CA key; the key lives in <out>-ca/ (0700), where `mac certs` finds it to add identities."""
    out = tmp_path / "certs"
    apart = certs.ca_key_dir(out)
    assert apart == tmp_path / "certs-ca"
    certs.make_certs(out, 2, run="r", ca_dir=apart)
    assert _private_keys_of_the_ca(out, out / "ca.pem") == []
    assert _private_keys_of_the_ca(tmp_path / "certs-ca", out / "ca.pem") == [tmp_path / "certs-ca" / "ca.key"]
    ca = (out / "ca.pem").read_bytes()
    certs.make_certs(out, 3, run="r", ca_dir=apart)  # one more actor, same CA: the key was found apart
    assert (out / "ca.pem").read_bytes() == ca
    certs.verify_cert(_cert(out / "actor-2.pem"), _cert(out / "ca.pem"), "actor-2")
    # a folder of the old layout (ca.key beside the identities): the key is moved out, the CA kept
    (tmp_path / "certs-ca" / "ca.key").rename(out / "ca.key")
    certs.make_certs(out, 3, run="r", ca_dir=apart)
    assert not (out / "ca.key").exists() and (tmp_path / "certs-ca" / "ca.key").is_file()
    assert (out / "ca.pem").read_bytes() == ca


def test_without_a_kept_ca_key_the_ca_is_new_only_when_an_identity_must_be_made(tmp_path):
    """mac up --secure keeps no CA key at all (every service of a run reads the run folder as the same user):
    valid certificates are kept, and one more identity means a new CA and every identity remade."""
    out = tmp_path / "run" / "certs"
    certs.make_certs(out, 1, ca_dir=None)
    assert _private_keys_of_the_ca(tmp_path, out / "ca.pem") == []
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    certs.make_certs(out, 1, ca_dir=None)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    certs.make_certs(out, 2, ca_dir=None)
    assert (out / "ca.pem").read_bytes() != before["ca.pem"]
    for name in ("router", "actor-0", "actor-1"):
        certs.load_identity(out, name)
    assert _private_keys_of_the_ca(tmp_path, out / "ca.pem") == []


def test_revoking_an_identity_drops_its_rules_and_files(tmp_path):
    import typer
    from typer.testing import CliRunner

    from mac import certs_cmd

    app = typer.Typer()
    app.command()(certs_cmd.certs)
    runner = CliRunner()
    out = tmp_path / "c"
    assert runner.invoke(app, ["--out", str(out), "--actors", "3", "--run", "r1"]).exit_code == 0
    res = runner.invoke(app, ["--out", str(out), "--run", "r1", "--revoke", "actor-1"])
    assert res.exit_code == 0, res.output
    assert "revoked actor-1" in res.output
    assert json.loads((out / "revoked.json").read_text()) == ["actor-1"]
    assert not (out / "actor-1.pem").exists() and not (out / "actor-1.key").exists()
    acl = json.loads((out / "acl.json").read_text())
    assert acl == bus.acl_config("r1", ["0", "2"])  # the other actors keep theirs (the count came from the folder)
    assert "actor-1" not in {s["id"] for s in acl["subjects"]}
    # making the folder again never brings a revoked identity back
    assert runner.invoke(app, ["--out", str(out), "--actors", "3", "--run", "r1"]).exit_code == 0
    assert not (out / "actor-1.pem").exists()
    assert json.loads((out / "acl.json").read_text()) == bus.acl_config("r1", ["0", "2"])
    # a library caller that asks for a revoked actor by count is told so
    with pytest.raises(certs.CertError, match="actor-1 is revoked"):
        certs.make_certs(out, 3, run="r1", skip_revoked=False)
    assert runner.invoke(app, ["--out", str(out), "--revoke", "ca"]).exit_code != 0
