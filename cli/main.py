"""The `hybrid-impulse` command: one entry point, one module per subcommand.

Each subcommand's module defines `add_arguments(parser)` and `run(args) -> int`; it is imported
only when chosen, so `hybrid-impulse replay` never pays for torch or FastAPI.
"""
import argparse
import importlib
import sys

# command -> (module, one-line help)
COMMANDS = {
    "replay": ("cli.replay", "run a scene and write its trajectory (impulse-scene/1)"),
    "datagen": ("learner.datagen", "record teacher impulses from scene sweeps"),
    "train": ("cli.train", "train a model ensemble and register it"),
    "evaluate": ("bench.evaluate", "measure a model on held-out launches (METRICS.md)"),
    "serve": ("service.server", "start the HTTP service"),
}
# bench target -> (module, one-line help)
BENCHES = {
    "engine": ("bench.engine_speed", "microseconds per step beside pymunk (Chipmunk2D)"),
    "certified": ("bench.certified_speed", "the certified solve against plain passes to the same certificate"),
    "stability": ("bench.stability_table", "the hard-case suite with every method"),
    "service": ("bench.service_load", "concurrent HTTP clients stepping worlds"),
    "worlds": ("bench.worlds_batch", "a batch step against separate requests; a snapshot and its restore"),
    "request-cost": ("bench.request_cost", "a step request inside the process against the trivial handler"),
    "speed-vs-error": ("bench.report", "the speed-against-error report"),
    "online": ("bench.online_loop", "the hybrid's deferral, buffer cost and retraining loop"),
    "graph-study": ("bench.graph_study", "a study: message passing over the contact graph at low K"),
    "start-study": ("bench.start_study", "a study: a learned start for the certified solve, beside perfect starts"),
    "k-curve": ("bench.k_curve", "prediction rate, deferral and cost against the passes K before the network"),
}


def _usage():
    lines = ["usage: hybrid-impulse COMMAND [options]", "", "commands:"]
    for name, (_, text) in COMMANDS.items():
        lines.append(f"  {name:<16}{text}")
    lines.append(f"  {'bench TARGET':<16}benchmarks: " + ", ".join(BENCHES))
    for name, (_, text) in BENCHES.items():
        lines.append(f"    {name:<16}{text}")
    return "\n".join(lines)


def _run_module(module_name, prog, argv):
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=prog, description=module.__doc__.splitlines()[0] if module.__doc__ else None)
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv)) or 0


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "bench":
        if not rest or rest[0] not in BENCHES:
            print(_usage(), file=sys.stderr)
            return 2
        module_name, _ = BENCHES[rest[0]]
        return _run_module(module_name, f"hybrid-impulse bench {rest[0]}", rest[1:])
    if command not in COMMANDS:
        print(f"unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    return _run_module(COMMANDS[command][0], f"hybrid-impulse {command}", rest)


if __name__ == "__main__":
    sys.exit(main())
