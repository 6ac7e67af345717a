# Appendix D ablation: unit types and start positions fixed.
base: smax_smacv2_5_units.yaml
env:
  fix_unit_types: true
  fix_start_positions: true
# Appendix D ablation: unit types and start positions fixed.
base: smax_smacv2_5_units.yaml
env:
  fix_unit_types: true
  fix_start_positions: true
