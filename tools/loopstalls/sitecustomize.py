"""Where the event loop's stalls go: a profiler of the loop's iterations, loaded by `site`.

    .venv/bin/python tools/loop_stalls.py run <dir> -- .venv/bin/python -m benchmarks.fairness --flood --seconds 25
    .venv/bin/python tools/loop_stalls.py show <dir>

Every Python process started with these variables (the bridge, the simulator, the benchmark
itself) writes `<dir>/stalls-<pid>.json` at exit: each loop iteration whose work (from the
selector's return to its next call) took more than STALL_MS (default 60), with the handles it ran
(task or callback names and milliseconds), the collections longer than 5 ms inside it, and
stack samples of the loop thread taken every 5 ms while it ran. Also each handle's total time and
count over the run, and a histogram of the iterations' work. With the bridge it also writes
`<dir>/probes-<pid>.json`: for node 1, the wait of each RawSample between its read and its feed
(the input lane), and board time to paho's write for each `accelbridge/1/position` (less its
smallest, as the benchmark does); and, per published position of node 1, when its sample was
read, fed, queued in the sink and handed to paho, with the simulator's send times (`sends-<pid>`),
so that `show` splits its latency into stages; and the bridge's CPU time. A record, not a maintained tool: it patches asyncio's and the
bridge's internals by name.
"""

import os

_dir = os.environ.get("STALLPROF")
if _dir:
    import asyncio
    import asyncio.base_events
    import asyncio.events
    import atexit
    import collections
    import gc
    import json
    import selectors
    import sys
    import threading
    import time

    STALL_S = float(os.environ.get("STALL_MS", "60")) / 1e3
    clock = time.perf_counter
    state = {"start": None, "handles": [], "gc": [], "samples": [], "gc_t0": None}
    stalls = []
    iters = collections.Counter()
    total = collections.Counter()
    count = collections.Counter()
    work_hist = collections.Counter()
    main_ident = threading.get_ident()

    def _name(h):
        cb = getattr(h, "_callback", None)
        owner = getattr(cb, "__self__", None)
        if isinstance(owner, asyncio.Task):
            coro = owner.get_coro()
            return f"task:{owner.get_name()}:{getattr(coro, '__qualname__', coro)}"
        return getattr(cb, "__qualname__", repr(cb))[:120]

    orig_run = asyncio.events.Handle._run  # noqa: SLF001  the profiler times every handle the loop runs

    def _run(self):
        name = _name(self) if state["start"] is not None else None
        t0 = clock()
        try:
            return orig_run(self)
        finally:
            if state["start"] is not None:
                dt = clock() - t0
                total[name] += dt
                count[name] += 1
                if dt > 0.002:
                    state["handles"].append((name, round(dt * 1e3, 2)))
                else:
                    state["handles"].append(("<small>", dt * 1e3))

    asyncio.events.Handle._run = _run  # noqa: SLF001  (as above)

    def _gc(phase, info):
        if phase == "start":
            state["gc_t0"] = clock()
        elif state["gc_t0"] is not None:
            dt = clock() - state["gc_t0"]
            if dt > 0.005 and state["start"] is not None:
                state["gc"].append((info["generation"], round(dt * 1e3, 1)))

    gc.callbacks.append(_gc)

    def _wrap_select(sel_cls):
        orig = sel_cls.select

        def select(self, timeout=None):
            start = state["start"]
            if start is not None and threading.get_ident() == main_ident:
                work = clock() - start
                b = 0
                while b < 12 and work > 0.0005 * 2**b:
                    b += 1
                work_hist[b] += 1
                if work > STALL_S:
                    hs = state["handles"]
                    big = [h for h in hs if h[0] != "<small>"]
                    small = [h for h in hs if h[0] == "<small>"]
                    agg = collections.Counter()
                    for n, d in big:
                        agg[n] += d
                    samples = collections.Counter(state["samples"])
                    stalls.append(
                        {
                            "t": round(time.time(), 3),
                            "work_ms": round(work * 1e3, 1),
                            "handles": len(hs),
                            "small": len(small),
                            "small_ms": round(sum(d for _, d in small), 1),
                            "big": sorted(big, key=lambda x: -x[1])[:15],
                            "big_by_name": agg.most_common(10),
                            "gc": state["gc"],
                            "stacks": samples.most_common(8),
                        }
                    )
                state["start"] = None
            r = orig(self, timeout)
            if threading.get_ident() == main_ident:
                state["start"] = clock()
                state["handles"], state["gc"], state["samples"] = [], [], []
            return r

        sel_cls.select = select

    _wrap_select(selectors.EpollSelector)

    def _sampler():
        while True:
            time.sleep(0.005)
            start = state["start"]
            if start is None or clock() - start < 0.03:
                continue
            f = sys._current_frames().get(main_ident)  # noqa: SLF001  the loop thread's stack, sampled
            stack = []
            while f is not None and len(stack) < 14:
                co = f.f_code
                stack.append(f"{os.path.basename(co.co_filename)}:{co.co_name}:{f.f_lineno}")
                f = f.f_back
            state["samples"].append(" < ".join(stack))

    threading.Thread(target=_sampler, daemon=True).start()

    def _dump():
        with open(os.path.join(_dir, f"stalls-{os.getpid()}.json"), "w") as fh:
            json.dump(
                {
                    "argv": sys.argv,
                    "stalls": stalls,
                    "total_s": total.most_common(40),
                    "count": count.most_common(40),
                    "work_hist_0.5ms_x2^b": sorted(work_hist.items()),
                },
                fh,
                indent=1,
            )

    atexit.register(_dump)

if _dir:
    import importlib.abc
    import importlib.machinery

    probes = {"lane": [], "queue": [], "paho": [], "qlane": []}
    # node 1's path, stage by stage: [board t, read, fed, queued in the sink, handed to paho] for
    # each published position (joined on its t), and the simulator's sends [wall, last board t]
    stages, sends, fed = {}, [], [None]

    def _patch(name, module):
        if name == "bridge.core.dispatch":
            orig_feed = module.Dispatcher.feed

            def feed(self, t, event, _o=orig_feed):
                if getattr(event, "node", None) == 1:
                    now = time.time()
                    fed[0] = (t, now)
                    if type(event).__name__ == "RawSample":
                        probes["lane"].append((now, now - t))
                return _o(self, t, event)

            module.Dispatcher.feed = feed
        elif name == "bridge.sinks.mqtt":
            orig_pe = module.MqttSink.publish_estimate

            def publish_estimate(self, est, _o=orig_pe):
                if est.node == 1:
                    now = time.time()
                    probes["queue"].append((now, now - est.t))
                    if est.kind == "filtered" and fed[0] is not None:
                        stages[round(est.t, 6)] = [est.t, *fed[0], now, None]
                return _o(self, est)

            module.MqttSink.publish_estimate = publish_estimate
        elif name == "bridge.sinks.mqtt_client":
            orig_pn = module.MqttClient.publish_nowait

            def publish_nowait(self, topic, payload, *a, _o=orig_pn, **k):
                if topic.endswith("/1/position"):
                    now = time.time()
                    t = json.loads(payload)["t"]
                    probes["paho"].append((now, now - t))
                    row = stages.get(round(t, 6))
                    if row is not None:
                        row[4] = now
                return _o(self, topic, payload, *a, **k)

            module.MqttClient.publish_nowait = publish_nowait
        elif name == "device_sim.transports":
            orig_send = module.UartTcpServer.send

            async def send(self, frames, _o=orig_send):
                if frames:
                    sends.append((time.time(), frames[-1][0]))
                    if len(sends) % 250 == 0:  # (the benchmark kills the simulator: no atexit)
                        path = os.path.join(_dir, f"sends-{os.getpid()}.json")
                        with open(path + ".tmp", "w") as fh:
                            json.dump(sends, fh)
                        os.replace(path + ".tmp", path)
                return await _o(self, frames)

            module.UartTcpServer.send = send

    class _Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path, target=None):
            if fullname not in (
                "bridge.core.dispatch",
                "bridge.sinks.mqtt",
                "bridge.sinks.mqtt_client",
                "device_sim.transports",
            ):
                return None
            spec = importlib.machinery.PathFinder.find_spec(fullname, path)
            if spec is None or spec.loader is None:
                return spec
            loader = spec.loader
            orig_exec = loader.exec_module

            def exec_module(module, _o=orig_exec):
                _o(module)
                _patch(fullname, module)

            loader.exec_module = exec_module
            return spec

    sys.meta_path.insert(0, _Finder())

    def _dump_probes():
        if any(probes.values()):
            probes["stages"] = [row for row in stages.values() if row[4] is not None]
            probes["cpu_s"] = time.process_time()  # the process's CPU time over the run (its wall: the run's)
            with open(os.path.join(_dir, f"probes-{os.getpid()}.json"), "w") as fh:
                json.dump(probes, fh)

    atexit.register(_dump_probes)
