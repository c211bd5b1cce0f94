"""Privacy audit: the paper's image inversion attack and a storage check of private scenes.

``run_audit`` trains one U-Net inverter per input kind (RGB, feature, label renders and the
client's 2D segmentation) on training scenes and scores its reconstructions on a held-out
scene (or a disjoint part of a single scene); ``storage_audit`` checks what a private scene
file holds. ``gsffs privacy-audit`` is the command.

Modules: ``config`` (AuditConfig, AUDIT_PROFILES), ``inputs`` (the maps an attacker inverts),
``inverter`` (the U-Net), ``protocol`` (run_audit), ``storage`` (the private file check),
``family`` (the generated rooms of the no-argument mode). Import from them directly: this
package file imports nothing, so reading the audit's profile names stays cheap.
"""
