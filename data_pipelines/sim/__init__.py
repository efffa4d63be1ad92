"""HPT-sim: a physically grounded simulator that writes HPT stores (`python -m data_pipelines.simulate`).

  objects    the 20 classification objects, random pretraining objects, the 4 rig probes
  contact    gel indentation, Winkler pressure, brush-model friction, wrench
  motions    press, twist, slide, grasp as force and pose tracks
  optical    gel-camera renderers: GelSight Mini and GelSight (Taxim), 9DTact
  taxel      taxel-array renderers: Xela uSkin, the TAC-02 stand-in
  episodes   one episode of every split from the parts above
  simulator  presets and the parallel, atomic generation of a store
  preview    a contact sheet of any store (`python -m data_pipelines.preview`)
"""
