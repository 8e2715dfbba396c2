for d in gpu_r0 gpu_src gpu_r0 gpu_src; do
  (cd /work/main/$d && PYTHONPATH=/work/main/$d timeout 900 /tmp/venv/bin/python experiments/bench_env.py --batches 16 --segments 10 --steps 4 --repeats 3 --sdf tree --out /tmp/s17/ab_$d > /tmp/s17/ab_$d.log 2>&1)
  echo "$d $(grep -h '^{' /tmp/s17/ab_$d.log | tail -1 | python3 -c 'import json,sys; r=json.loads(sys.stdin.read()); print(r["contact_slots"], r["compile_s"], round(r["env_steps_per_s"],2))')"
done
