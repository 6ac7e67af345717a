# Appendix D ablation: start positions fixed.
base: smax_smacv2_5_units.yaml
env:
  fix_start_positions: true
# Appendix D ablation: start positions fixed.
base: smax_smacv2_5_units.yaml
env:
  fix_start_positions: true
