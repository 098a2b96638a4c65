"""What every test shares: the signals the test processes start with."""

import signal

# A shell runs a background job (`nohup .ci/run &`) with SIGINT ignored, and an ignored signal stays ignored in
# every process a test starts, so Python in them installs no Ctrl-C handler and the tests that press Ctrl-C on a
# child (view, cluster, run) see it ignored. A handler here is reset to the default in each child at exec.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
