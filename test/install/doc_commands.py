# SPDX-License-Identifier: Apache-2.0
r"""The commands a user would type, taken from README.md and doc/*.md, and how to run them.

Every line of a fenced code block (``sh``, ``bash``, ``console`` or untagged) that starts with
one of :data:`COMMAND` is a command; a trailing ``\\`` or an open quote continues it on the next
line, and a ``#`` comment after it is dropped. test_install_docs.py runs each one as written,
after the substitutions below, and fails with the file, the line and the command.

Placeholders (the convention for what the markdown writes in capitals or brackets):

======================  =============================================================
in the markdown         what runs
======================  =============================================================
``[--record]`` etc.     the option is given (``[X]`` -> ``X``)
``BAG [BAG...]``        two finished bags (synthetic, test/helpers/bagtools.py)
``[--label LABEL ...]`` ``--label first --label second`` (one label per bag)
``BAG``                 a bag whose recorder was killed -9 (unfinished, no metadata.yaml)
``OUT``, ``DIR``        a new directory in the test's scratch directory
``<unique name>``       a name of its own (a CAN ``virtual`` channel)
``/tmp/...``            the same path under the test's scratch directory
======================  =============================================================

Files a command reads exist in its working directory (a scratch directory that looks like a
clone: the checkout's top-level entries as symlinks, no ``runs/``): ``runs/today/bags/*`` (two
finished bags), ``torque_bag/`` and ``velocity_bag/`` (finished bags of each formulation) and
``runs/bags/track_5s`` (an unfinished bag, as doc/recording.md's context says).
``.venv/bin/...``, bare ``tensegrity-*`` and ``python`` are the venv's (as after
``. .venv/bin/activate``); ``ros2 ...`` runs with the colcon install sourced.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import re

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / 'README.md', *sorted((ROOT / 'doc').glob('*.md'))]
COMMAND = re.compile(r'^(ros2 (run|param|launch|topic|service|lifecycle)\s|tensegrity-\w'
                     r'|\.venv/bin/|python -m tensegrity_mpc|make\s|make$)')
SHELL_BLOCKS = {'', 'sh', 'bash', 'console', 'shell'}

PLACEHOLDERS = [          # (regex in the markdown, replacement; {name}s filled by the test)
    (r'BAG \[BAG\.\.\.\]', '{bag} {bag2}'),
    (r'\[--label LABEL \.\.\.\]', '--label first --label second'),
    (r'\[(--[\w-]+)\]', r'\1'),
    (r'\bBAG\b', '{killed}'),
    (r'\b(OUT|DIR)\b', '{out}'),
    (r'<unique name>', '{channel}'),
    (r'(?<![\w/.])/tmp/', '{tmp}/'),
]

# Commands that are not run here, and why (each must still be in the docs).
NOT_RUN = {
    'make test': 'this suite itself',
    "make test TEST_ARGS='-m install'": 'this layer itself',
    'make demo': "README's `tensegrity-experiment paper --record` (run below) in a fresh venv",
    'make bench': 'the benchmarks (about 7 minutes, under a lock of their own); the quick form '
                  'is test/graph/test_bench.py',
    'make bench BENCH_ARGS=--quick': 'test/graph/test_bench.py runs exactly this',
    '.venv/bin/python -m bench.mpc_step --record': 'rewrites bench/results (a benchmark)',
    '.venv/bin/python -m bench.loop_latency --duration 60 --executors single events --hog both':
        'a 60 s x 4 benchmark with a CPU hog',
    '.venv/bin/python -m bench.loop_latency --duration 60 --executors events --hog both '
    '--layouts processes composed': 'a 60 s x 4 benchmark with a CPU hog',
    'ros2 run tensegrity_mpc hw_interface --ros-args ... -p emulate_devices:=false -p '
    'interface:=socketcan -p channel:=can0': 'needs the real rig on can0',
    'ros2 run tensegrity_mpc hw_interface --ros-args -r __ns:=/tensegrity -p '
    'emulate_devices:=false -p interface:=socketcan -p channel:=can0': 'needs the real rig on '
                                                                      'can0',
    'ros2 run tensegrity_mpc hw_interface --ros-args -r __ns:=/tensegrity -p autostart:=true '
    '-p emulate_devices:=false -p interface:=socketcan -p channel:=can0 &':
        'the rig PC of the two-computer setup (can0, enp3s0); test/graph/test_dds_netns.py runs '
        'this split in network namespaces with plant_sim in place of hw_interface',
    'ros2 run tensegrity_mpc tension_loop --ros-args -r __ns:=/tensegrity':
        'the rig PC of the two-computer setup (test/graph/test_dds_netns.py)',
    'ros2 run tensegrity_mpc mpc_controller --ros-args -r __ns:=/tensegrity &':
        'the operator PC of the two-computer setup (test/graph/test_dds_netns.py)',
    '.venv/bin/tensegrity-experiment sweep paper --seeds 0-19 --out /tmp/sweep20':
        "issue 15's 20-seed acceptance (160 runs, 2 min on 2 cores); the README's next sweep "
        'command runs the same tool on 50 runs',
}


@dataclass(frozen=True)
class Long:
    """A command that runs until stopped: when it is up, what Ctrl-C may end it with."""

    up: tuple[str, ...]          # regexes its output shows once it is up and working
    codes: tuple[int, ...] = (0,)
    settle: float = 1.0          # s to let it work once up, before Ctrl-C


MPC_UP = r'mpc_controller: \w+ formulation'
PLANT_UP = r'plant_sim: Ts '
# (command regex, how it runs); first match wins; anything else runs to completion (exit 0)
LONG = [
    (r'^\.venv/bin/tensegrity-bringup .*--record',
     Long((PLANT_UP, MPC_UP, r'recording \d+ topics'))),
    (r'^\.venv/bin/tensegrity-bringup ', Long((PLANT_UP, MPC_UP))),
    # graph experiments (real time, `paper` 2 minutes): up = the first experiment is past
    # 1 s of its trajectory. Ctrl-C ends a run with Python's KeyboardInterrupt (killed by
    # SIGINT: -2 here, 130 in a shell); nothing may be left running
    (r'^\.venv/bin/tensegrity-experiment (?!sweep )(?!.*--lockstep)',
     Long((r'^  \w+\s+[1-9][0-9.]* /',), codes=(0, 130, -2))),
    (r'^ros2 launch tensegrity_mpc tensegrity_sim_launch\.py', Long((MPC_UP,))),
    # the upstream ros2 CLI ends a verb on Ctrl-C with exit 2 (ros2cli/cli.py: rc = SIGINT)
    (r'^ros2 topic pub -r ', Long((r'publishing #10\b',), codes=(0, 2), settle=0.0)),
    (r'^ros2 run tensegrity_mpc recorder ', Long((r'recording \d+ topics',), settle=1.5)),
    (r'^ros2 run tensegrity_mpc hw_interface ', Long((r'active: drives enabled',))),
]
# on a running graph (the docs' own `ros2 launch ... tensegrity_sim_launch.py`)
NEEDS_GRAPH = re.compile(r'^ros2 (param|topic|service|lifecycle) |'
                         r'^ros2 run tensegrity_mpc (experiment|recorder) ')
GRAPH = 'ros2 launch tensegrity_mpc tensegrity_sim_launch.py'
# output that means the command did not do what the docs say, whatever its exit code
# (`ros2 param set` exits 0 after "Setting parameter failed")
FAILED = re.compile(r'Traceback \(most recent call last\)|Setting parameter failed'
                    r'|Node not found|process has died|^\S+: error: |command not found'
                    r'|No such file or directory', re.M)
SUCCEEDED = [             # (command regex, what its output must show)
    (r'^ros2 param set ', r'Set parameter successful'),
    (r'^ros2 param get ', r'(value is|values are):'),
    (r'^ros2 run tensegrity_mpc experiment ', r'saved .* samples'),
    (r'^\.venv/bin/tensegrity-experiment (?!sweep )', r'wrote \S+metrics\.json'),
    (r'^\.venv/bin/tensegrity-experiment sweep ', r'wrote \S+sweep\.csv, report\.md'),
    (r'^\.venv/bin/tensegrity-experiment identify --record .*tensegrity-identify ',
     r'wrote \S+identified\.yaml'),
]


@dataclass(frozen=True)
class DocCommand:
    """One command as the markdown shows it."""

    file: str                    # relative to the checkout
    line: int                    # 1-based line of its first line
    text: str                    # as written (continuation lines joined, comment dropped)

    @property
    def where(self) -> str:
        return f'{self.file}:{self.line}'

    @property
    def ros(self) -> bool:
        return self.text.startswith('ros2 ')

    @property
    def long(self) -> Long | None:
        return next((how for rx, how in LONG if re.search(rx, self.text)), None)

    @property
    def needs_graph(self) -> bool:
        return bool(NEEDS_GRAPH.search(self.text))

    def expected(self) -> list[str]:
        return [want for rx, want in SUCCEEDED if re.search(rx, self.text)]


def _strip_comment(text: str) -> tuple[str, bool]:
    """Drop a trailing ``# ...`` outside quotes; return (text, whether quotes are open)."""
    quote = None
    for i, c in enumerate(text):
        if quote:
            if c == quote:
                quote = None
        elif c in '\'"':
            quote = c
        elif c == '#' and (i == 0 or text[i - 1].isspace()):
            return text[:i].rstrip(), False
    return text.rstrip(), quote is not None


def extract(path: Path) -> list[DocCommand]:
    """Every command in the shell code blocks of one markdown file."""
    out: list[DocCommand] = []
    lines = path.read_text().splitlines()
    rel = str(path.relative_to(ROOT))
    fence = None
    i = 0
    while i < len(lines):
        stripped = lines[i].strip()
        if stripped.startswith('```'):
            fence = None if fence is not None else stripped[3:].strip().lower()
            i += 1
            continue
        if fence is None or fence not in SHELL_BLOCKS or not COMMAND.match(stripped):
            i += 1
            continue
        start, buf = i, stripped
        while True:
            text, open_quote = _strip_comment(buf)
            if open_quote and i + 1 < len(lines):          # a quoted argument goes on
                i += 1
                buf = buf + '\n' + lines[i]
            elif text.endswith('\\') and i + 1 < len(lines):   # continuation line
                i += 1
                buf = text[:-1].rstrip() + ' ' + lines[i].strip()
            else:
                break
        joined = text if '\n' in text else re.sub(r'\s+', ' ', text)
        out.append(DocCommand(rel, start + 1, joined.strip()))
        i += 1
    return out


def all_commands() -> list[DocCommand]:
    return [c for doc in DOCS for c in extract(doc)]


def substitute(text: str, values: dict[str, str]) -> str:
    """Apply the placeholder convention; fail on a placeholder it does not know."""
    for rx, repl in PLACEHOLDERS:
        text = re.sub(rx, repl, text)
    for k, v in values.items():
        text = text.replace('{' + k + '}', v)
    unquoted = re.sub(r'"[^"]*"|\'[^\']*\'', '', text)
    left = re.findall(r'<[^>]+>|\.\.\.|\[[^\]]*\]|\b[A-Z]{3,}\b', unquoted)
    assert not left, f'placeholder(s) {left} without a convention (doc_commands.PLACEHOLDERS)'
    return text

