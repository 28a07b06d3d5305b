# Functions over 80 lines outside tests (not tests/, benches/, tests.rs files or a #[cfg(test)] tail), longest first: length, file, name, line.
# A brace count, not a parser (issue 28: no function over about 80 lines). Run: python3 scripts/fn_lengths.py [REPO_ROOT]
import re,subprocess,sys
root=sys.argv[1] if len(sys.argv)>1 else '.'
files=subprocess.check_output("git ls-files '*.rs'",shell=True,cwd=root,text=True).split()
out=[]
for f in files:
    if '/tests/' in f or f.startswith('tests/') or '/benches/' in f or f.startswith('benches/') or f.endswith('/tests.rs') or '/tests/' in f: continue
    lines=open(root+'/'+f).read().split('\n')
    test_start=next((i for i,l in enumerate(lines) if l.startswith('#[cfg(test)]')),None)
    i=0
    while i<len(lines):
        if test_start is not None and i>=test_start: break
        m=re.match(r'\s*(pub(\([^)]*\))?\s+)?(const\s+)?(async\s+)?(unsafe\s+)?fn\s+(\w+)',lines[i])
        if m:
            depth=0;started=False;j=i
            while j<len(lines):
                for ch in lines[j]:
                    if ch=='{': depth+=1;started=True
                    elif ch=='}': depth-=1
                if started and depth==0: break
                if not started and lines[j].rstrip().endswith(';'): break
                j+=1
            n=j-i+1
            if started and n>80: out.append((n,f,m.group(6),i+1))
            i=j+1 if started else i+1
        else: i+=1
for n,f,name,l in sorted(out,reverse=True): print(n,f,name,l)
print(len(out),'functions over 80 lines outside tests')
