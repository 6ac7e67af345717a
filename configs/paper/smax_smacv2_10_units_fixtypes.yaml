# Appendix D ablation: unit types fixed.
base: smax_smacv2_10_units.yaml
env:
  fix_unit_types: true
# Appendix D ablation: unit types fixed.
base: smax_smacv2_10_units.yaml
env:
  fix_unit_types: true
