defaults:
  - resvdn_config
  - _self_

# VDN's fields, BenchMARL's defaults
delay_value: True
loss_function: "l2"
# RES (Pan et al. 2021): inverse temperature and the weight of lambda*(Q_tot - R)^2
res_beta: 0.05
res_lambda: 0.05
# "res", or "max" for VDN with a double-Q max target
target: "res"
