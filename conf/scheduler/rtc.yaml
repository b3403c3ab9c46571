# RTC baseline (lerobot's RTC through the policy adapter): d_RTC = 8, g = 20, execution horizon s = 28.
name: rtc
delay_steps: 8
gap_steps: 20
execution_horizon: 28
