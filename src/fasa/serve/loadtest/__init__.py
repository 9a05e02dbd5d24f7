"""`fasa loadtest`: N simulated robots replaying recorded episodes against a policy server.

* :mod:`~fasa.serve.loadtest.recording`: the episodes replayed, recorded in the simulator and saved as one npz;
* :mod:`~fasa.serve.loadtest.record_command`: `fasa loadtest-record`, the command that records them;
* :mod:`~fasa.serve.loadtest.robots`: the robots that drive a server, and the report of one run;
* :mod:`~fasa.serve.loadtest.launch`: one configuration's `fasa serve` as a child process (``--serve``);
* :mod:`~fasa.serve.loadtest.summary`: a sweep's reports tabled (``--summarize``).

Importing it loads no torch (the client side of `fasa serve` needs none).
"""

from fasa.serve.loadtest.launch import ServerProcess, start_server, stop_server
from fasa.serve.loadtest.recording import Episode, load_episodes, record_episodes, save_episodes
from fasa.serve.loadtest.robots import RobotLog, format_report, run_loadtest
from fasa.serve.loadtest.summary import summarize_results

__all__ = [
    "Episode",
    "RobotLog",
    "ServerProcess",
    "format_report",
    "load_episodes",
    "record_episodes",
    "run_loadtest",
    "save_episodes",
    "start_server",
    "stop_server",
    "summarize_results",
]
