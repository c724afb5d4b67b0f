method_settings:
  airloop:
    bn_mode: frozen
    lr: 0.003
    margin: 0.1
    momentum: 0
    steps_per_frame: 0.5
    variant: reference
  ewc:
    bn_mode: frozen
    lr: 0.003
    margin: 0.1
    momentum: 0
    steps_per_frame: 1
    variant: paper
  finetune:
    bn_mode: frozen
    lr: 0.003
    margin: 0.1
    momentum: 0
    steps_per_frame: 1
    variant: paper
  ifgir:
    bn_mode: frozen
    lr: 0.003
    margin: 0.1
    momentum: 0
    steps_per_frame: 0.5
    variant: reference
  joint:
    bn_mode: frozen
    lr: 0.003
    margin: 0.1
    momentum: 0
    steps_per_frame: 1
    variant: paper
  rkd:
    bn_mode: frozen
    lr: 0.003
    margin: 0.1
    momentum: 0
    steps_per_frame: 0.5
    variant: reference
  rmas:
    bn_mode: frozen
    lr: 0.003
    margin: 0.1
    momentum: 0
    steps_per_frame: 0.5
    variant: reference
  si:
    bn_mode: frozen
    lr: 0.003
    margin: 0.1
    momentum: 0
    steps_per_frame: 1
    variant: paper
