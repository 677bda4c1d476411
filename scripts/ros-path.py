"""Make Debian's ROS 1 Python packages importable in this venv (after its own packages), when installed.

Debian installs rospy and the message packages into /usr/lib/python3/dist-packages for its python3.11;
a .pth file appends that folder to the venv's path, so the venv's own pinned packages still come first.
Without them nothing is written (and a stale file is removed): the live-ROS tests then skip, naming
what to install.
"""

import sys
import sysconfig
from pathlib import Path

DEBIAN = Path("/usr/lib/python3/dist-packages")
pth = Path(sysconfig.get_paths()["purelib"]) / "torquewatch-debian-ros.pth"
if (DEBIAN / "rospy").is_dir() and sys.version_info[:2] == (3, 11):
    if not pth.exists() or pth.read_text().strip() != str(DEBIAN):
        pth.write_text(f"{DEBIAN}\n")
elif pth.exists():
    pth.unlink()
