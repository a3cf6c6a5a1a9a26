"""Credentials for a Flower deployment over TLS with authenticated SuperNodes (Flower 1.42).

Flower 1.42 secures a deployment with two separate things:

* **TLS** on the SuperLink (``--ssl-ca-certfile``, ``--ssl-certfile``, ``--ssl-keyfile``:
  one HTTPS port for the Fleet, Control and runtime APIs); SuperNodes verify it with
  ``--root-certificates ca.crt``, the ``flwr`` CLI with ``root-certificates`` in its
  SuperLink connection. The server certificate must name every address it is reached at
  (subject alternative names: here DNS names and IP addresses).
* **SuperNode authentication** (``--enable-supernode-auth`` on the SuperLink, which needs
  TLS): every SuperNode holds an EC private key on a NIST curve in OpenSSH format
  (``--auth-supernode-private-key``) and signs each Fleet request with it; the SuperLink only
  activates a node whose public key an operator registered beforehand with
  ``flwr supernode register KEY.pub`` (the Control API). A node whose key is not registered
  is refused at activation and never gets a node id.

:func:`make_tls` writes a self-signed CA and a server certificate signed by it;
:func:`make_node_key` writes one SuperNode's key pair (the same files as
``ssh-keygen -t ecdsa -b 384 -N "" -f KEY``). ``python -m fedrl.flower.credentials DIR
--host HOST ... --node mg_1 ...`` writes both.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey,
               fmt: serialization.PrivateFormat) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, fmt,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def make_tls(folder: str | Path, hosts: Sequence[str] = ("localhost", "127.0.0.1"),
             days: int = 365) -> dict[str, Path]:
    """A self-signed CA (``ca.crt``, ``ca.key``) and a server certificate it signs
    (``server.pem``, ``server.key``) valid for ``hosts`` (DNS names or IP addresses) for
    ``days``. Returns the paths by name (``ca``, ``ca_key``, ``cert``, ``key``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP384R1())
    ca = (x509.CertificateBuilder().subject_name(_name("brfed federation CA"))
          .issuer_name(_name("brfed federation CA")).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start)
          .not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                       crl_sign=True, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False,
                                       decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                         critical=False)
          .sign(ca_key, hashes.SHA384()))
    key = ec.generate_private_key(ec.SECP384R1())
    cert = (x509.CertificateBuilder().subject_name(_name(hosts[0] if hosts else "superlink"))
            .issuer_name(ca.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.SubjectAlternativeName([_san(h) for h in hosts]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA384()))
    paths = {"ca": folder / "ca.crt", "ca_key": folder / "ca.key",
             "cert": folder / "server.pem", "key": folder / "server.key"}
    paths["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(paths["ca_key"], ca_key, serialization.PrivateFormat.TraditionalOpenSSL)
    _write_key(paths["key"], key, serialization.PrivateFormat.TraditionalOpenSSL)
    return paths


def make_node_key(folder: str | Path, name: str) -> tuple[Path, Path]:
    """One SuperNode's authentication key pair: ``NAME`` (the EC P-384 private key, OpenSSH
    format, for ``--auth-supernode-private-key``) and ``NAME.pub`` (the public key to
    register with ``flwr supernode register``). Returns both paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP384R1())
    private, public = folder / name, folder / f"{name}.pub"
    _write_key(private, key, serialization.PrivateFormat.OpenSSH)
    public.write_bytes(key.public_key().public_bytes(serialization.Encoding.OpenSSH,
                                                     serialization.PublicFormat.OpenSSH)
                       + f" {name}\n".encode())
    return private, public


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m fedrl.flower.credentials DIR --host H ... --node MG ...``."""
    p = argparse.ArgumentParser(prog="python -m fedrl.flower.credentials",
                                description="TLS certificates for a SuperLink and "
                                            "authentication keys for SuperNodes")
    p.add_argument("folder")
    p.add_argument("--host", action="append", default=[],
                   help="an address the SuperLink is reached at (repeat; default "
                        "localhost and 127.0.0.1)")
    p.add_argument("--node", action="append", default=[],
                   help="a SuperNode to make a key pair for (repeat)")
    p.add_argument("--days", type=int, default=365)
    args = p.parse_args(argv)
    paths = make_tls(args.folder, args.host or ("localhost", "127.0.0.1"), args.days)
    for name, path in paths.items():
        print(f"{name}: {path}")
    for node in args.node:
        private, public = make_node_key(Path(args.folder) / "nodes", node)
        print(f"{node}: {private} (private), {public} (register it)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
