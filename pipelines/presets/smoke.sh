# A few minutes end to end on 2 cores: every stage runs for real on tiny sizes (CI's pipeline check).
BASE_RECORD=(sim_preset=base_corpus episodes.static=3 episodes.dynamic=1 image_size=64 workers=1)
RECORD=(episodes.static=2 episodes.dynamic=2 episodes.distractor_static=1 image_size=64 workers=1 time_limit_s=6)
IMPORT=(use_videos=false workers=1)
TRAIN_BASE=(steps=20 batch_size=8 checkpoint_every=10)
FINETUNE=(steps=10 batch_size=8 checkpoint_every=5)
EVENTS=(batch_size=32 "label_dims=[x,y]")
DECODER=(steps=30 eval_every=15 checkpoint_every=15 decoder.d_model=32 decoder.n_layers=1 batch_size=64)
CALIBRATE=()
BENCHMARK=(trials=1 "methods=[sync,gap5,event,event_featdist]" "settings=[dynamic_obstacle,distractor_static_obstacle]"
           time_limit_s=4 workers=1
           "robustness.latencies=[spikes]" "robustness.methods=[event,event_adaptive]"
           "robustness.settings=[dynamic_obstacle]" robustness.trials=1)
BENCHMARK_EXPERT=(trials=1 "methods=[gap45,event_featdist,event_oracle]" "settings=[dynamic_obstacle]" time_limit_s=4 workers=1)
