for d in gpu_src main gpu_src main; do
  R=/work/main; [ $d = gpu_src ] && R=/work/main/gpu_src
  (cd $R && PYTHONPATH=$R timeout 900 /tmp/venv/bin/python experiments/bench_env.py --batches 16 --segments 10 --steps 4 --repeats 3 --sdf grid --out /tmp/s17/abg_$d > /tmp/s17/abg_$d.log 2>&1)
  echo "$d $(grep -h '^{' /tmp/s17/abg_$d.log | tail -1 | python3 -c 'import json,sys; r=json.loads(sys.stdin.read()); print(r["contact_slots"], r["compile_s"], round(r["env_steps_per_s"],2), r["failures"], r["penetration_max_ok_mm"])')"
done
