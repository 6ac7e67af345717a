# Appendix D ablation: start positions fixed.
base: smax_smacv2_10_units.yaml
env:
  fix_start_positions: true
# Appendix D ablation: start positions fixed.
base: smax_smacv2_10_units.yaml
env:
  fix_start_positions: true
