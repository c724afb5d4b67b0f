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
  finetune:
    bn_mode: frozen
    lr: 0.003
    margin: 0.3
    momentum: 0
    steps_per_frame: 1
    variant: paper
