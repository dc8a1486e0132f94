import re,sys,statistics as st
arm=None; d={}; g={}
for line in open(sys.argv[1]):
    if line.startswith('== '):
        arm=re.sub(r',? round \d+','',line[3:].strip()); continue
    m=re.match(r'candle f32 GEMM 2048³: ([\d.]+) GFLOP/s wall',line)
    if m: g.setdefault(arm,[]).append(float(m.group(1)))
    if line.startswith('| 10 poses'):
        c=[x.strip() for x in line.strip().strip('|').split('|')]
        d.setdefault((arm,c[0]),[]).append((float(c[1]),float(c[3])))
arms=list(dict.fromkeys(a for a,_ in d))
meas=list(dict.fromkeys(m for _,m in d))
print('GEMM 2048³ best per round, GFLOP/s:')
for a in arms: print(' ',a,':',' / '.join(f'{x:.0f}' for x in g[a]))
print('| measurement | '+' | '.join(arms)+' |')
print('|---|'+'---|'*len(arms))
for m in meas:
    row=[]
    for a in arms:
        v=d[(a,m)]
        row.append(f'{st.median(x[0] for x in v):.3f} s wall, {st.median(x[1] for x in v):.2f} CPU-s')
    print(f'| {m} | '+' | '.join(row)+' |')
