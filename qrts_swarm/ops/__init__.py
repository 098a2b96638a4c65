"""ops: the tools around a run, one folder per concern.

    live/      control, monitor, faults: a live run's bus, from another process
    analysis/  experiments, study, report, figures: offline, from run directories and results.json
    bench/     benchmarks beside rps and of the bus
    export/    the Robotarium script carrying a trained table
"""
