"""The bundled scenes (TOML) and their data, shipped inside the wheel as ``warp_organs.scenes``
(a package-dir mapping of the top-level ``scenes/`` folder, like the kernels); found through
:data:`warp_organs.scene.SCENES_DIR`. Not code: this file only makes the folder a package."""
