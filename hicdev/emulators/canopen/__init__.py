"""An emulated CANopen slave (CiA 301), built once: the object store and its services.

:class:`CanopenSlave` composes them; device profiles (the Copley CiA 402
drive, the CiA 406 encoder, the CiA 401 I/O module) subclass it.
"""

from hicdev.emulators.canopen.emcy import ERR_COMMUNICATION, ERR_GENERIC, LASTING_ERRORS
from hicdev.emulators.canopen.nmt import NMT_BOOT, NMT_OPERATIONAL, NMT_PREOP, NMT_STOPPED
from hicdev.emulators.canopen.pdo import PDO_INVALID
from hicdev.emulators.canopen.sdo import SDO_SERVER_TIMEOUT
from hicdev.emulators.canopen.slave import CanopenSlave
from hicdev.emulators.canopen.store import Abort, Obj, ObjectStore

__all__ = ["Abort", "CanopenSlave", "ERR_COMMUNICATION", "ERR_GENERIC", "LASTING_ERRORS", "NMT_BOOT",
           "NMT_OPERATIONAL", "NMT_PREOP", "NMT_STOPPED", "Obj", "ObjectStore", "PDO_INVALID",
           "SDO_SERVER_TIMEOUT"]
