"""The credentials of a TLS deployment with authenticated SuperNodes
(:mod:`fedrl.flower.credentials`): a server certificate a client holding only the CA accepts
for the names it was made for (and refuses for others), and SuperNode keys in the format
Flower 1.42 loads. No Flower process runs here (the deployment test does that)."""

from __future__ import annotations

import socket
import ssl
import threading

import pytest

pytest.importorskip("cryptography")

from cryptography.hazmat.primitives import serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402

from fedrl.flower.credentials import main, make_node_key, make_tls  # noqa: E402


def _handshake(paths: dict, name: str) -> str:
    """A TLS handshake over a local socket: the server with its certificate, the client
    trusting only the CA and checking ``name``. Returns the negotiated version."""
    server_ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server_ctx.load_cert_chain(paths["cert"], paths["key"])
    client_ctx = ssl.create_default_context(cafile=str(paths["ca"]))
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def serve() -> None:
        conn, _ = listener.accept()
        try:
            with server_ctx.wrap_socket(conn, server_side=True) as tls:
                tls.recv(1)
        except (ssl.SSLError, OSError):
            pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        with socket.create_connection(("127.0.0.1", port)) as raw, \
                client_ctx.wrap_socket(raw, server_hostname=name) as tls:
            version = tls.version()
            tls.sendall(b"x")
            return version
    finally:
        thread.join(timeout=5)
        listener.close()


def test_the_server_certificate_is_trusted_through_the_ca_for_its_names_only(tmp_path):
    paths = make_tls(tmp_path, ("localhost", "127.0.0.1"))
    assert _handshake(paths, "localhost").startswith("TLS")
    assert _handshake(paths, "127.0.0.1").startswith("TLS")
    with pytest.raises(ssl.SSLCertVerificationError):
        _handshake(paths, "superlink.example.org")
    other = make_tls(tmp_path / "other")          # another CA's certificate is refused
    with pytest.raises(ssl.SSLCertVerificationError):
        _handshake({**paths, "ca": other["ca"]}, "localhost")
    assert oct(paths["key"].stat().st_mode & 0o777) == "0o600"


def test_supernode_keys_are_nist_ec_keys_in_openssh_format(tmp_path):
    private, public = make_node_key(tmp_path, "mg_1")
    key = serialization.load_ssh_private_key(private.read_bytes(), None)   # as flower-supernode
    pub = serialization.load_ssh_public_key(public.read_bytes())          # as flwr register
    assert isinstance(key, ec.EllipticCurvePrivateKey) and isinstance(key.curve, ec.SECP384R1)
    assert pub.public_numbers() == key.public_key().public_numbers()
    assert public.read_text().startswith("ecdsa-sha2-nistp384 ")
    other, _ = make_node_key(tmp_path, "mg_2")
    assert other.read_bytes() != private.read_bytes()


def test_the_command_writes_the_certificates_and_one_key_pair_per_node(tmp_path, capsys):
    assert main([str(tmp_path), "--host", "127.0.0.1", "--node", "mg_1", "--node", "mg_2"]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["ca.crt", "ca.key", "nodes", "server.key", "server.pem"]
    assert sorted(p.name for p in (tmp_path / "nodes").iterdir()) == \
        ["mg_1", "mg_1.pub", "mg_2", "mg_2.pub"]
    assert "register it" in capsys.readouterr().out
