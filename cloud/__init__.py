"""The cloud part of the paper's bench (Kim et al., AVEC 2018, §2.1, §2.3.3): a long-term
eco-speed planner reached over a network link, never over CAN.

It imports neither ``plant`` nor ``bench`` nor the ECU firmware: the cloud does not see the
plant's exact parameters, only what a request tells it (the vehicle parameters the EPC may
know, the route, the signal plans), and it owns its energy model.
"""
