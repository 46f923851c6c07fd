"""A minimal in-memory Hugging Face Hub on loopback, for tests of the real huggingface_hub push and pull code paths.

These machines cannot reach huggingface.co, so a test that wants ``HfApi.create_repo`` / ``upload_folder`` /
``create_commit`` and ``hf_hub_download`` / ``snapshot_download`` to run for real starts :class:`LocalHub` and points a
subprocess at it with ``HF_ENDPOINT`` (huggingface_hub reads it at import time). Built on the standard library only
(``http.server`` in a thread), bound to 127.0.0.1 on a free port.

It implements what huggingface_hub 1.33 sends in those flows, and nothing else:

* ``POST /api/repos/create`` (409 when the repo exists, which ``exist_ok=True`` accepts);
* ``GET /api/models/{repo}`` and ``/api/models/{repo}/revision/{rev}`` (``repo_info``: ``sha`` and ``siblings``);
* ``GET /api/models/{repo}/tree/{rev}[/{path}]`` (``list_repo_tree``, used by ``snapshot_download``);
* ``POST /api/models/{repo}/preupload/{rev}``: every file is ``"regular"``, so no LFS or Xet transfer is involved and
  the content travels base64 in the commit (the client leaves the choice to the server; ``oid`` is the git blob id of
  the file already there, so unchanged files are skipped as on the real hub);
* ``POST /api/models/{repo}/commit/{rev}`` (NDJSON: a header line, then ``file`` / ``deletedFile`` /
  ``deletedFolder`` lines; ``lfsFile`` is refused since LFS is never offered);
* ``POST /api/models/{repo}/tag/{rev}`` (``create_tag``) and ``POST /api/validate-yaml`` (a README's metadata block
  must parse as a YAML mapping; 400 with ``errors`` otherwise);
* ``HEAD`` / ``GET /{repo}/resolve/{rev}/{path}`` with ``ETag`` (git blob id), ``X-Repo-Commit`` and
  ``Content-Length`` and no Xet headers, so ``file_download`` takes its plain HTTP path; ``GET`` honours ``Range``.

One call of those flows ignores ``HF_ENDPOINT``: ``RepoCard.validate`` (which LeRobot's ``generate_model_card`` calls
before every policy push) posts to the hard-coded ``https://huggingface.co/api/validate-yaml``. Run the subprocess
through this module (``python tests/hub_server.py -m lerobot.scripts.lerobot_train ...`` or ``... -c CODE ...``):
it installs, with huggingface_hub's documented ``set_client_factory``, an HTTP client whose requests to
``https://huggingface.co`` go to ``HF_ENDPOINT`` instead (see :func:`route_huggingface_co`); the hub records them in
:attr:`LocalHub.rerouted`. Every other request already goes to ``HF_ENDPOINT`` by itself.

Writes need ``Authorization: Bearer <token>``. Errors carry the ``X-Error-Code`` header the client maps to its
exceptions (``RepoNotFound``, ``RevisionNotFound``, ``EntryNotFound``). Every request is recorded
(:attr:`LocalHub.requests`); requests it does not implement get a 404 and land in :attr:`LocalHub.unhandled`, so a
test can check that the client needed nothing more.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import runpy
import sys
import threading
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

_REPO = r"(?P<repo>[\w.\-]+/[\w.\-]+)"
_PREFIX = r"/api/(?P<kind>model|dataset|space)s/" + _REPO
_RESOLVE = re.compile(r"/(?:(?P<kind>dataset|space)s/)?" + _REPO + r"/resolve/(?P<rev>[^/]+)/(?P<path>.+)")
_FRONT_MATTER = re.compile(r"^\s*---\r?\n([\s\S]*?)\r?\n---(?:\r?\n|$)")
_COMMIT_OID = re.compile(r"^[0-9a-f]{40}$")
#: Set by :func:`route_huggingface_co` on the requests it redirects: the URL they were addressed to.
REROUTED_HEADER = "X-Local-Hub-Rerouted-From"


def git_blob_id(data: bytes) -> str:
    """The git blob sha1 of ``data`` (what the hub returns as a regular file's oid and ETag)."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


@dataclass
class Commit:
    oid: str
    summary: str
    files: dict[str, bytes]
    parent: str | None


@dataclass
class Repo:
    repo_id: str
    kind: str
    commits: dict[str, Commit] = field(default_factory=dict)
    refs: dict[str, str] = field(default_factory=dict)  # branch -> commit oid
    tags: dict[str, str] = field(default_factory=dict)  # tag -> commit oid

    def resolve(self, revision: str) -> Commit | None:
        revision = unquote(revision)
        oid = self.refs.get(revision) or self.tags.get(revision)
        if oid is None and _COMMIT_OID.match(revision):
            oid = revision
        return self.commits.get(oid) if oid else None


class HubError(Exception):
    def __init__(self, status: int, message: str, code: str | None = None, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.message, self.code, self.headers = status, message, code, headers or {}


class LocalHub:
    """The hub server, as a context manager: ``with LocalHub() as hub: ... hub.endpoint ... hub.files("a/b")``."""

    def __init__(self, token: str = "hf_local_test"):
        self.token = token
        self.repos: dict[str, Repo] = {}
        self.requests: list[tuple[str, str]] = []  # (method, path) in arrival order
        self.unhandled: list[tuple[str, str]] = []
        self.rerouted: list[str] = []  # URLs the client addressed to huggingface.co, not to HF_ENDPOINT
        self._lock = threading.Lock()
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> LocalHub:
        handler = type("Handler", (_Handler,), {"hub": self})
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, name="local-hub", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._thread.join(timeout=10)
            self._server = self._thread = None

    @property
    def endpoint(self) -> str:
        if self._server is None:
            raise RuntimeError("the hub is not running: use it as a context manager")
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    # ------------------------------------------------------------------ inspection
    def files(self, repo_id: str, revision: str = "main", kind: str = "model") -> dict[str, bytes]:
        """The files of ``repo_id`` at ``revision``: path -> content."""
        with self._lock:
            repo = self.repos.get(f"{kind}:{repo_id}")
            commit = repo.resolve(revision) if repo else None
            if commit is None:
                raise KeyError(f"no {kind} repo {repo_id} with a revision {revision!r}")
            return dict(commit.files)

    def commits(self, repo_id: str, kind: str = "model") -> list[str]:
        """The commit summaries on ``main``, oldest first."""
        with self._lock:
            repo = self.repos.get(f"{kind}:{repo_id}")
            if repo is None:
                raise KeyError(f"no {kind} repo {repo_id}")
            out, oid = [], repo.refs.get("main")
            while oid is not None:
                commit = repo.commits[oid]
                out.append(commit.summary)
                oid = commit.parent
            return out[::-1]

    def endpoints_hit(self, start: int = 0, stop: int | None = None) -> list[str]:
        """The distinct requests (of ``requests[start:stop]``), in order of first use, with repo ids, revisions and
        file paths replaced by placeholders."""
        seen: dict[str, None] = {}
        for method, path in self.requests[start:stop]:
            seen.setdefault(f"{method} {_template(path)}")
        return list(seen)

    # ------------------------------------------------------------------ the API (called under the lock)
    def _repo(self, kind: str, repo_id: str) -> Repo:
        repo = self.repos.get(f"{kind}:{repo_id}")
        if repo is None:
            raise HubError(404, f"Repository {repo_id} not found", "RepoNotFound")
        return repo

    def _commit(self, repo: Repo, revision: str) -> Commit:
        commit = repo.resolve(revision)
        if commit is None:
            raise HubError(404, f"Invalid rev id: {unquote(revision)}", "RevisionNotFound")
        return commit

    def _new_commit(self, repo: Repo, branch: str, summary: str, files: dict[str, bytes]) -> Commit:
        parent = repo.refs.get(branch)
        digest = hashlib.sha1(f"{repo.repo_id}\0{parent}\0{summary}\0{len(repo.commits)}".encode())
        for path in sorted(files):
            digest.update(f"\0{path}\0{git_blob_id(files[path])}".encode())
        commit = Commit(digest.hexdigest(), summary, files, parent)
        repo.commits[commit.oid] = commit
        repo.refs[branch] = commit.oid
        return commit

    def create_repo(self, body: dict) -> tuple[int, dict]:
        name, organization = body.get("name"), body.get("organization")
        if not name or not organization:
            raise HubError(400, "name and organization are required (this hub has no users to default to)")
        kind = body.get("type") or "model"
        repo_id = f"{organization}/{name}"
        url = f"{self.endpoint}/{repo_id}" if kind == "model" else f"{self.endpoint}/{kind}s/{repo_id}"
        key = f"{kind}:{repo_id}"
        if key in self.repos:
            return 409, {"error": "You already created this model repo", "url": url}
        repo = self.repos[key] = Repo(repo_id, kind)
        self._new_commit(repo, "main", "initial commit", {})
        return 200, {"url": url, "name": repo_id, "id": repo_id}

    def repo_info(self, kind: str, repo_id: str, revision: str) -> dict:
        repo = self._repo(kind, repo_id)
        commit = self._commit(repo, revision)
        return {
            "id": repo_id,
            "modelId": repo_id,
            "sha": commit.oid,
            "private": False,
            "disabled": False,
            "gated": False,
            "tags": [],
            "siblings": [
                {"rfilename": p, "size": len(d), "blobId": git_blob_id(d)} for p, d in sorted(commit.files.items())
            ],
        }

    def tree(self, kind: str, repo_id: str, revision: str, path: str, recursive: bool) -> list[dict]:
        commit = self._commit(self._repo(kind, repo_id), revision)
        prefix = f"{path.strip('/')}/" if path.strip("/") else ""
        entries: dict[str, dict] = {}
        for file, data in sorted(commit.files.items()):
            if not file.startswith(prefix):
                continue
            parts = file[len(prefix) :].split("/")
            for depth in range(1, len(parts)):
                folder = prefix + "/".join(parts[:depth])
                entries.setdefault(
                    folder, {"type": "directory", "path": folder, "oid": hashlib.sha1(folder.encode()).hexdigest()}
                )
                if not recursive:
                    break
            if recursive or len(parts) == 1:
                entries[file] = {"type": "file", "path": file, "size": len(data), "oid": git_blob_id(data)}
        if prefix and not entries:
            raise HubError(404, f"{path} does not exist on {revision}", "EntryNotFound")
        return list(entries.values())

    def preupload(self, kind: str, repo_id: str, revision: str, body: dict) -> dict:
        repo = self._repo(kind, repo_id)
        existing = repo.resolve(revision)
        files = existing.files if existing else {}
        return {
            "files": [
                {
                    "path": f["path"],
                    "uploadMode": "regular",
                    "shouldIgnore": False,
                    "oid": git_blob_id(files[f["path"]]) if f["path"] in files else None,
                }
                for f in body.get("files", [])
            ]
        }

    def commit(self, kind: str, repo_id: str, revision: str, payload: bytes) -> dict:
        repo = self._repo(kind, repo_id)
        branch = unquote(revision)
        if branch not in repo.refs:
            raise HubError(
                404, f"Invalid rev id: {branch} (this hub commits to existing branches only)", "RevisionNotFound"
            )
        lines = [json.loads(line) for line in payload.splitlines() if line.strip()]
        if not lines or lines[0].get("key") != "header":
            raise HubError(400, "the commit payload must start with a header line")
        header = lines[0]["value"]
        if header.get("parentCommit") not in (None, repo.refs[branch]):
            raise HubError(412, f"parent commit {header['parentCommit']} is not the head of {branch}")
        files = dict(repo.commits[repo.refs[branch]].files)
        for line in lines[1:]:
            key, value = line["key"], line["value"]
            path = value["path"].strip("/")
            if key == "file":
                if value.get("encoding") != "base64":
                    raise HubError(400, f"unsupported encoding {value.get('encoding')!r} for {path}")
                files[path] = base64.b64decode(value["content"])
            elif key == "deletedFile":
                if files.pop(path, None) is None:
                    raise HubError(404, f"A file with this name doesn't exist: {path}", "EntryNotFound")
            elif key == "deletedFolder":
                files = {p: d for p, d in files.items() if not p.startswith(f"{path}/")}
            else:
                raise HubError(400, f"unsupported commit operation {key!r} (this hub offers regular uploads only)")
        commit = self._new_commit(repo, branch, header.get("summary", ""), files)
        prefix = "" if kind == "model" else f"{kind}s/"
        return {
            "success": True,
            "commitOid": commit.oid,
            "commitUrl": f"{self.endpoint}/{prefix}{repo_id}/commit/{commit.oid}",
        }

    def tag(self, kind: str, repo_id: str, revision: str, body: dict) -> dict:
        repo = self._repo(kind, repo_id)
        commit = self._commit(repo, revision)
        tag = body.get("tag")
        if not tag:
            raise HubError(400, "no tag name")
        if tag in repo.tags:
            raise HubError(409, f"Tag {tag} already exists")
        repo.tags[tag] = commit.oid
        return {"tag": tag, "commitOid": commit.oid}

    def validate_yaml(self, body: dict) -> tuple[int, dict]:
        """A README's metadata block must be a YAML mapping (the hub's schema checks are not reproduced)."""
        import yaml  # PyYAML, a huggingface_hub dependency

        front = _FRONT_MATTER.match(body.get("content", ""))
        try:
            meta = yaml.safe_load(front[1]) if front else {}
        except yaml.YAMLError as err:
            return 400, {"errors": [{"message": f"invalid YAML metadata: {err}"}], "warnings": []}
        if not isinstance(meta, dict | None):
            return 400, {"errors": [{"message": "the YAML metadata is not a mapping"}], "warnings": []}
        return 200, {"errors": [], "warnings": []}

    def resolve_file(self, kind: str, repo_id: str, revision: str, path: str) -> tuple[Commit, bytes]:
        commit = self._commit(self._repo(kind, repo_id), revision)
        data = commit.files.get(path)
        if data is None:
            raise HubError(404, f"Entry not found: {path}", "EntryNotFound", {"X-Repo-Commit": commit.oid})
        return commit, data


def _template(path: str) -> str:
    path = urlsplit(path).path
    path = re.sub(r"^/api/(model|dataset|space)s/[^/]+/[^/]+", r"/api/\1s/{repo_id}", path)
    path = re.sub(r"(/revision|/preupload|/commit|/tag)/[^/]+$", r"\1/{revision}", path)
    path = re.sub(r"/tree/[^/]+(/.*)?$", r"/tree/{revision}[/{path}]", path)
    return re.sub(r"^/[^/]+/[^/]+/resolve/[^/]+/.+$", "/{repo_id}/resolve/{revision}/{path}", path)


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive, as httpx expects; every response carries a Content-Length
    hub: LocalHub

    def log_message(self, format: str, *args: Any) -> None:  # the test's output stays quiet
        pass

    # ------------------------------------------------------------------ plumbing
    def _body(self) -> bytes:
        if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
            chunks = []
            while True:
                size = int(self.rfile.readline().split(b";")[0].strip(), 16)
                if size == 0:
                    while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                        pass
                    return b"".join(chunks)
                chunks.append(self.rfile.read(size))
                self.rfile.readline()
        return self.rfile.read(int(self.headers.get("Content-Length") or 0))

    def _json_body(self) -> dict:
        raw = self._body()
        return json.loads(raw) if raw else {}

    def _send(self, status: int, body: bytes = b"", headers: dict[str, str] | None = None, head: bool = False) -> None:
        self.send_response(status)
        headers = {"Content-Type": "application/json", **(headers or {})}
        headers.setdefault("Content-Length", str(len(body)))
        for key, value in headers.items():
            self.send_header(key, value)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _send_json(self, status: int, data: Any) -> None:
        self._send(status, json.dumps(data).encode())

    def _authorized(self) -> None:
        if self.headers.get("Authorization") != f"Bearer {self.hub.token}":
            raise HubError(401, "Invalid credentials in Authorization header")

    def _dispatch(self, method: str) -> None:
        split = urlsplit(self.path)
        path, query = split.path, parse_qs(split.query)
        hub = self.hub
        with hub._lock:
            hub.requests.append((method, self.path))
            if rerouted := self.headers.get(REROUTED_HEADER):
                hub.rerouted.append(rerouted)
        try:
            # Every body is read before answering, so that keep-alive connections stay in sync.
            body = self._body() if method not in ("GET", "HEAD") else b""
            with hub._lock:
                self._route(method, path, query, body)
        except HubError as err:
            headers = {"X-Error-Message": err.message, **err.headers}
            if err.code:
                headers["X-Error-Code"] = err.code
            self._send(err.status, json.dumps({"error": err.message}).encode(), headers, head=method == "HEAD")

    def _route(self, method: str, path: str, query: dict, body: bytes) -> None:
        hub = self.hub
        if method == "POST" and path == "/api/repos/create":
            self._authorized()
            return self._send_json(*hub.create_repo(json.loads(body or b"{}")))
        if method == "POST" and path == "/api/validate-yaml":
            return self._send_json(*hub.validate_yaml(json.loads(body or b"{}")))
        if method == "GET" and (m := re.fullmatch(_PREFIX + r"(?:/revision/(?P<rev>[^/]+))?", path)):
            return self._send_json(200, hub.repo_info(m["kind"], m["repo"], m["rev"] or "main"))
        if method == "GET" and (m := re.fullmatch(_PREFIX + r"/tree/(?P<rev>[^/]+)(?:/(?P<path>.*))?", path)):
            recursive = query.get("recursive", ["false"])[0].lower() in ("true", "1")
            return self._send_json(200, hub.tree(m["kind"], m["repo"], m["rev"], unquote(m["path"] or ""), recursive))
        if method == "POST" and (m := re.fullmatch(_PREFIX + r"/(?P<op>preupload|commit|tag)/(?P<rev>[^/]+)", path)):
            self._authorized()
            if query.get("create_pr"):
                raise HubError(400, "this hub does not open pull requests")
            if m["op"] == "commit":
                return self._send_json(200, hub.commit(m["kind"], m["repo"], m["rev"], body))
            op = hub.preupload if m["op"] == "preupload" else hub.tag
            return self._send_json(200, op(m["kind"], m["repo"], m["rev"], json.loads(body or b"{}")))
        if method in ("GET", "HEAD") and (m := _RESOLVE.fullmatch(path)):
            return self._resolve(method, m["kind"] or "model", m["repo"], m["rev"], unquote(m["path"]))
        hub.unhandled.append((method, self.path))
        raise HubError(404, f"{method} {path} is not implemented by the local hub")

    def _resolve(self, method: str, kind: str, repo_id: str, revision: str, path: str) -> None:
        commit, data = self.hub.resolve_file(kind, repo_id, revision, path)
        headers = {
            "Content-Type": "application/octet-stream",
            "ETag": f'"{git_blob_id(data)}"',
            "X-Repo-Commit": commit.oid,
            "Accept-Ranges": "bytes",
        }
        status = 200
        byte_range = self.headers.get("Range")
        if method == "GET" and byte_range and (r := re.fullmatch(r"bytes=(\d+)-(\d*)", byte_range.strip())):
            start = int(r[1])
            end = int(r[2]) if r[2] else len(data) - 1
            headers["Content-Range"] = f"bytes {start}-{end}/{len(data)}"
            data, status = data[start : end + 1], 206
        headers["Content-Length"] = str(len(data))
        self._send(status, data, headers, head=method == "HEAD")

    def do_GET(self) -> None:  # http.server's naming
        self._dispatch("GET")

    def do_HEAD(self) -> None:
        self._dispatch("HEAD")

    def do_POST(self) -> None:
        self._dispatch("POST")

    def do_PUT(self) -> None:
        self._dispatch("PUT")

    def do_DELETE(self) -> None:
        self._dispatch("DELETE")


# ---------------------------------------------------------------------- the client side, in the subprocess
def route_huggingface_co(endpoint: str) -> None:
    """Make huggingface_hub's shared HTTP client send requests addressed to ``https://huggingface.co`` to
    ``endpoint`` (marked with :data:`REROUTED_HEADER`), through its public ``set_client_factory``. Everything else
    about the client is huggingface_hub's default (its request hook, redirects, no timeout)."""
    import httpx
    from huggingface_hub import set_client_factory
    from huggingface_hub.utils._http import default_client_factory

    target = httpx.URL(endpoint)

    class ToEndpoint(httpx.BaseTransport):
        def __init__(self) -> None:
            self._inner = httpx.HTTPTransport()

        def handle_request(self, request: httpx.Request) -> httpx.Response:
            request.headers[REROUTED_HEADER] = str(request.url)
            request.url = request.url.copy_with(scheme=target.scheme, host=target.host, port=target.port)
            request.headers["Host"] = target.netloc.decode()
            return self._inner.handle_request(request)

        def close(self) -> None:
            self._inner.close()

    def factory() -> httpx.Client:
        default = default_client_factory()
        hooks = default.event_hooks
        default.close()
        return httpx.Client(
            event_hooks=hooks, follow_redirects=True, timeout=None, mounts={"https://huggingface.co": ToEndpoint()}
        )

    set_client_factory(factory)


def main(argv: list[str]) -> None:
    """``hub_server.py -m MODULE ARGS...`` / ``hub_server.py -c CODE ARGS...``: run a module or code as ``python``
    would, with :func:`route_huggingface_co` to ``$HF_ENDPOINT`` installed first."""
    if len(argv) < 2 or argv[0] not in ("-m", "-c"):
        raise SystemExit("usage: hub_server.py (-m MODULE | -c CODE) [ARGS...]")
    # Run as a script, this file's folder (tests/) heads sys.path: take it off, as `python -m` / `-c` would have it.
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != here]
    route_huggingface_co(os.environ["HF_ENDPOINT"])
    if argv[0] == "-m":
        sys.argv = [argv[1], *argv[2:]]
        runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
    else:
        sys.argv = ["-c", *argv[2:]]
        exec(compile(argv[1], "<string>", "exec"), {"__name__": "__main__"})


if __name__ == "__main__":
    main(sys.argv[1:])
