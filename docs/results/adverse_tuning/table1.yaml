method_settings:
  airloop:
    bn_mode: frozen
    lambdas:
      rkd: 0.2
      rmas: 10.0
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: reference
  ewc:
    bn_mode: frozen
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: paper
  finetune:
    bn_mode: frozen
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: paper
  ifgir:
    bn_mode: frozen
    lambdas:
      ifgir: 0.2
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: reference
  joint:
    bn_mode: frozen
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: paper
  rkd:
    bn_mode: frozen
    lambdas:
      rkd: 0.2
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: reference
  rmas:
    bn_mode: frozen
    lambdas:
      rmas: 10.0
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: reference
  si:
    bn_mode: frozen
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: paper
