# Several devices or nodes through Lightning's own DDP (each rank reads its own shard of the data).
#   one machine, all GPUs:   lift3dvla fit -c <config> -c configs/trainer/ddp.yaml
#   several nodes:           add --trainer.num_nodes N and launch once per node (torchrun or SLURM set the ranks)
#   CPU processes (gloo):    --trainer.accelerator cpu --trainer.devices 2
trainer:
  strategy: ddp
  devices: auto
  num_nodes: 1
  use_distributed_sampler: true
