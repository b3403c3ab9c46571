# RTC baseline (lerobot's RTC through the policy adapter): d_RTC = 8, g = 20; its execution horizon
# s = g + d = 28. This file is the one source of the preset (eventvla.sim.methods reads it).
name: rtc
delay_steps: 8
gap_steps: 20
