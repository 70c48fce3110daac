"""The plumbing every process shares: zenoh sessions and their configuration, the service shell
(statistics, RPC replies, logging), the client API, and starting the stack's processes.

Math libraries run single-threaded in every process of the stack: a 1 kHz loop does small matrix
operations, and a BLAS thread pool that busy-waits between them would take a core from the loop.
This is set here, before numpy loads, so that it holds for services, clients and benches alike.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from whleaper.net.client import RpcError, StackClient  # noqa: E402
from whleaper.net.processes import Stack, free_port  # noqa: E402
from whleaper.net.transport import Service, make_config, open_session  # noqa: E402

__all__ = ["RpcError", "Service", "Stack", "StackClient", "free_port", "make_config", "open_session"]
