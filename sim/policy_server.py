"""A policy served from its own process, and the client that talks to it.

The interface is what a real robot's control computer would use: the robot side sends one
observation and gets back an action chunk. Transport is `multiprocessing.connection` over a
localhost TCP socket, authenticated with a random key (HMAC challenge) because messages are
pickled and unpickling untrusted bytes would execute code.

Messages (dicts; arrays are numpy, every reply carries ``ok``)::

    {"op": "hello"}              -> {"ok": True, "version": 1, "info": {...}}
    {"op": "reset", "seed": int|None} -> {"ok": True}
    {"op": "act", "obs": OBS}    -> {"ok": True, "chunk": (n, ACTION_DIM) float32, the whole chunk,
                                     "latency_s": float (inside the policy),
                                     "aux": {"depth": (K, H, W), "seg": (K, H, W)} or None}
    {"op": "close"}              -> {"ok": True}; the server exits
    any failure                  -> {"ok": False, "error": "<one sentence>", "exception": exc}

OBS is one observation of the policy protocol (geosem_common/policy.py): numpy arrays keyed as in
the dataset schema plus "instruction" (str). How much of a chunk runs is the client's loop's
choice (`sim.loop`), as for an in-process policy.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client, Listener

import numpy as np

from geosem_common.lifetime import watch_parent
from geosem_common.policy import reset_policy

# 2: "act" replies with the whole chunk (version 1 cut it to the policy's own n_action_steps and
# sent the whole one apart as "predicted").
PROTOCOL_VERSION = 2
AUX_ATTRS = ("last_aux", "last_predictions")  # where a policy may leave its heads' predictions


class PolicyServerError(RuntimeError):
    """The policy server failed to start or answered with an error; the message says why."""


def _policy_info(policy) -> dict:
    info = {"class": type(policy).__name__}
    for name in ("chunk_size", "resolution", "has_aux", "path"):
        value = getattr(policy, name, None)
        if isinstance(value, (int, float, str, bool)) or value is None:
            info[name] = value
        else:
            info[name] = str(value)
    return info


def _aux_of(policy) -> dict | None:
    for name in AUX_ATTRS:
        aux = getattr(policy, name, None)
        if aux:
            return {k: np.asarray(v) for k, v in aux.items()}
    return None


def handle(policy, message: dict) -> dict:
    """Answer one request; the policy's own exceptions become error replies."""
    op = message.get("op") if isinstance(message, dict) else None
    try:
        if op == "hello":
            return {"ok": True, "version": PROTOCOL_VERSION, "info": _policy_info(policy)}
        if op == "reset":
            if message.get("seed") is None:
                policy.reset()
            else:
                reset_policy(policy, message["seed"])
            return {"ok": True}
        if op == "act":
            t0 = time.perf_counter()
            chunk = np.asarray(policy.act(message["obs"]), dtype=np.float32)
            latency = time.perf_counter() - t0
            return {"ok": True, "chunk": chunk, "latency_s": latency, "aux": _aux_of(policy)}
        if op == "close":
            return {"ok": True}
        return {"ok": False, "error": f"unknown request {op!r}; expected hello, reset, act or close"}
    except Exception as e:  # reported to the client, which raises it on its side
        return {"ok": False, "error": f"{type(e).__name__}: {e}", "exception": _picklable(e)}


def _picklable(e: Exception):
    try:
        pickle.dumps(e)
        return e
    except Exception:
        return None


def limit_threads(threads: int | None) -> None:
    """Cap OpenMP/MKL threads of this process; before torch is imported the variables suffice."""
    if threads is None:
        return
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    torch = sys.modules.get("torch")  # already imported: tell it directly (sim does not import it)
    if torch is not None:
        torch.set_num_threads(threads)


def serve(factory, host: str, port: int, authkey: bytes, ready, threads: int | None = None,
          parent_pid: int | None = None) -> None:
    """Server process body: build the policy, report the address on `ready`, answer clients.

    One client at a time; the server exits on a "close" request or when `ready` (the parent's
    end of the pipe) closes, so it never outlives the process that started it.
    """
    # Ctrl-C reaches the whole process group: the parent handles it and stops this server (a
    # KeyboardInterrupt here would only print a traceback of a process nobody watches).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid is not None:
        watch_parent(parent_pid)  # also while the policy loads, before the pipe below is watched
    limit_threads(threads)
    try:
        policy = factory()
        listener = Listener((host, port), authkey=authkey)
    except Exception as e:
        ready.send({"ok": False, "error": f"{type(e).__name__}: {e}", "exception": _picklable(e)})
        return
    ready.send({"ok": True, "address": listener.address})
    threading.Thread(target=_exit_with_parent, args=(ready,), daemon=True).start()
    with listener:
        while True:
            try:
                conn = listener.accept()
            except (AuthenticationError, OSError, EOFError):
                continue  # a client without the key, or one that hung up during the handshake
            with conn:
                while True:
                    try:
                        message = conn.recv()
                    except (EOFError, OSError):
                        break  # client went away; accept the next one
                    reply = handle(policy, message)
                    conn.send(reply)
                    if isinstance(message, dict) and message.get("op") == "close":
                        return


def _exit_with_parent(ready) -> None:
    # The parent never writes to this pipe again: EOF means it is gone (even if it was killed
    # without running its cleanup), and a server without its owner must not linger.
    try:
        while True:
            ready.recv()
    except (EOFError, OSError):
        os._exit(0)


class PolicyServer:
    """Start `factory()` in a spawned process behind a localhost socket.

    with PolicyServer(factory) as server:
        client = server.client()
        chunk = client.act(obs)
    """

    def __init__(self, factory, host: str = "127.0.0.1", port: int = 0, start_timeout_s: float = 300.0,
                 threads: int | None = None):
        if start_timeout_s <= 0:
            raise ValueError(f"start_timeout_s ({start_timeout_s}) must be > 0")
        if threads is not None and threads < 1:
            raise ValueError(f"threads ({threads}) must be >= 1")
        self.threads = threads
        self.factory = factory
        self.host, self.port = host, port
        self.start_timeout_s = start_timeout_s
        self.authkey = os.urandom(32)
        self.address = None
        self.process = None
        self._ready = None
        self._clients: list[PolicyClient] = []

    def start(self) -> PolicyServer:
        # spawn: the server must not inherit the simulator's EGL context or torch state.
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self.process = ctx.Process(
            target=serve, args=(self.factory, self.host, self.port, self.authkey, child, self.threads, os.getpid()),
            daemon=True
        )
        self.process.start()
        child.close()
        self._ready = parent
        if not parent.poll(self.start_timeout_s):
            self.stop()
            raise PolicyServerError(f"the policy server did not start within {self.start_timeout_s:.0f} s")
        try:
            msg = parent.recv()
        except EOFError:
            self.stop()
            raise PolicyServerError(f"the policy server exited during start (exit code {self.process.exitcode})")
        if not msg["ok"]:
            self.stop()
            if msg.get("exception") is not None:
                raise msg["exception"]
            raise PolicyServerError(f"the policy server failed to start: {msg['error']}")
        self.address = msg["address"]
        return self

    def _ask_to_close(self, timeout_s: float) -> None:
        try:
            with PolicyClient(self.address, self.authkey, timeout_s=timeout_s) as c:
                c.close_server()
        except (OSError, EOFError, PolicyServerError):
            pass

    def client(self, timeout_s: float | None = None) -> PolicyClient:
        if self.address is None:
            raise PolicyServerError("the policy server is not running; call start() first")
        client = PolicyClient(self.address, self.authkey, timeout_s=timeout_s)
        self._clients.append(client)
        return client

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.process is None:
            return
        # The server answers one connection at a time: ours must close before the stop request.
        for c in self._clients:
            c.close()
        self._clients.clear()
        if self.address is not None and self.process.is_alive():
            # Asked to close within timeout_s, then terminated. The request runs beside this thread:
            # the connection's handshake has no timeout, and a server still busy with a connection
            # nobody closes (a client interrupted while it connected, its socket held by the
            # traceback) would never answer it.
            polite = threading.Thread(target=self._ask_to_close, args=(timeout_s,), daemon=True)
            polite.start()
            polite.join(timeout_s)
            self.process.join(timeout_s if not polite.is_alive() else 0)
        if self.process.is_alive():  # never started, or did not close when asked: nothing to wait for
            self.process.terminate()
            self.process.join(timeout_s)
        if self._ready is not None:
            self._ready.close()
        self.process = None
        self.address = None

    def __enter__(self) -> PolicyServer:
        return self.start() if self.process is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


class PolicyClient:
    """The robot side: implements the policy protocol (reset/act) by asking the server.

    After each act(): last_latency_s (inside the server's policy), last_roundtrip_s (request
    sent -> reply decoded, what the control loop waits), last_aux (the heads' predictions or None).
    """

    def __init__(self, address, authkey: bytes, timeout_s: float | None = None):
        self.timeout_s = timeout_s
        self.conn = Client(address, authkey=authkey)
        self.last_latency_s: float | None = None
        self.last_roundtrip_s: float | None = None
        self.last_aux: dict | None = None
        try:
            hello = self._request({"op": "hello"})
        except BaseException:  # an interrupt too: the server serves one connection and would wait on this one
            self.conn.close()
            raise
        if hello.get("version") != PROTOCOL_VERSION:
            raise PolicyServerError(f"server speaks protocol {hello.get('version')}, this client {PROTOCOL_VERSION}")
        self.info = hello["info"]

    def _request(self, message: dict) -> dict:
        self.conn.send(message)
        if self.timeout_s is not None and not self.conn.poll(self.timeout_s):
            raise PolicyServerError(f"no reply to {message['op']!r} within {self.timeout_s} s")
        reply = self.conn.recv()
        if not reply.get("ok"):
            if reply.get("exception") is not None:
                raise reply["exception"]
            raise PolicyServerError(reply.get("error", "the policy server answered with an error"))
        return reply

    def reset(self, seed: int | None = None) -> None:
        self._request({"op": "reset", "seed": seed})

    def act(self, observation: dict) -> np.ndarray:
        t0 = time.perf_counter()
        reply = self._request({"op": "act", "obs": observation})
        self.last_roundtrip_s = time.perf_counter() - t0
        self.last_latency_s = float(reply["latency_s"])
        self.last_aux = reply.get("aux")
        return reply["chunk"]

    def close_server(self) -> None:
        self._request({"op": "close"})

    def close(self) -> None:
        if not self.conn.closed:
            self.conn.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
