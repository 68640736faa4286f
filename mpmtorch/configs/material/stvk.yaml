# St. Venant-Kirchhoff, a torch-stress material (mpmtorch/physics/materials_stvk.py).
# Read once the configs build materials with Hydra instantiate (_target_); the current material.kind schema does
# not take it yet (tests skip it until then). Young's modulus and Poisson ratio stay per particle (scene / particles).
_target_: mpmtorch.physics.materials_stvk.StVenantKirchhoff
