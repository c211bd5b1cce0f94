"""Privacy audit: the paper's image inversion attack and a storage check of private scenes.

``run_audit`` trains one U-Net inverter per input kind (RGB, feature, label renders and the
client's 2D segmentation) on training scenes and scores its reconstructions on a held-out
scene (or a disjoint part of a single scene); ``storage_audit`` checks what a private scene
file holds. ``gsffs privacy-audit`` is the command.
"""

from gsffs.audit.config import AUDIT_PROFILES, AuditConfig, FamilyConfig, audit_profile
from gsffs.audit.inputs import INPUT_KINDS, collect_maps, split_views, view_maps
from gsffs.audit.inverter import UNetInverter, load_inverter, save_inverter, train_inverter
from gsffs.audit.protocol import run_audit
from gsffs.audit.storage import audit_private_file, storage_audit

__all__ = [
    "AUDIT_PROFILES",
    "INPUT_KINDS",
    "AuditConfig",
    "FamilyConfig",
    "UNetInverter",
    "audit_private_file",
    "audit_profile",
    "collect_maps",
    "load_inverter",
    "run_audit",
    "save_inverter",
    "split_views",
    "storage_audit",
    "train_inverter",
    "view_maps",
]
